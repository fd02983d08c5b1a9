# The paper's Seq1: Oxford -> DCC -> Riverside -> In-house (real data).
# Paths are relative to --data-root, a folder laid out as the public benchmark releases are:
#   benchmark_datasets/{oxford,inhouse_datasets}/...   submaps (.bin) as the PointNetVLAD release has them
#   MulRan/{DCC,Riverside}/...                          submaps (.npy, 4096x4, xyz/1000)
#   pickles/                                            training and evaluation pickles
# Pickle names follow the PointNetVLAD scripts (Oxford, In-house) and the MulRan scripts of the
# InCloud release; rename them here if yours differ. Submap paths inside the pickles are resolved
# under each environment's `root`, even when the pickle stores a foreign absolute path.
name: seq1
description: Oxford RobotCar -> MulRan DCC -> MulRan Riverside -> In-house
environments:
  - name: oxford
    root: benchmark_datasets
    train: pickles/Oxford/training_queries_baseline.pickle
    evaluation:
      - name: oxford
        mode: multi-session
        database: pickles/Oxford/oxford_evaluation_database.pickle
        query: pickles/Oxford/oxford_evaluation_query.pickle
    thresholds: {positive: 10, negative: 50, true_neighbour: 25}
  - name: dcc
    root: MulRan
    train: pickles/MulRan/DCC_train.pickle
    evaluation:
      - {name: dcc_02, mode: single-session, database: pickles/MulRan/DCC_02_test.pickle}
      - {name: dcc_03, mode: single-session, database: pickles/MulRan/DCC_03_test.pickle}
    thresholds: {positive: 10, negative: 20, time_window: 90, revisit_radius: 10, false_positive_radius: 20}
  - name: riverside
    root: MulRan
    train: pickles/MulRan/Riverside_train.pickle
    evaluation:
      - {name: riverside_02, mode: single-session, database: pickles/MulRan/Riverside_02_test.pickle}
      - {name: riverside_03, mode: single-session, database: pickles/MulRan/Riverside_03_test.pickle}
    thresholds: {positive: 10, negative: 20, time_window: 90, revisit_radius: 10, false_positive_radius: 20}
  - name: inhouse
    root: benchmark_datasets
    train: pickles/In-house/training_queries_refine.pickle
    evaluation:
      - name: university
        mode: multi-session
        database: pickles/In-house/university_evaluation_database.pickle
        query: pickles/In-house/university_evaluation_query.pickle
      - name: residential
        mode: multi-session
        database: pickles/In-house/residential_evaluation_database.pickle
        query: pickles/In-house/residential_evaluation_query.pickle
      - name: business
        mode: multi-session
        database: pickles/In-house/business_evaluation_database.pickle
        query: pickles/In-house/business_evaluation_query.pickle
    thresholds: {positive: 10, negative: 50, true_neighbour: 25}
