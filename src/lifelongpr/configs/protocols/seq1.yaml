# The paper's Seq1: Oxford -> DCC -> Riverside -> In-house (real data).
# Paths are relative to --data-root, a folder laid out as the public releases are:
#   benchmark_datasets/{oxford,inhouse_datasets}/...   submaps (.bin) of the PointNetVLAD release
#   MulRan/{DCC,Riverside}/<run>/Ouster/*.npy          MulRan as InCloud's pre-process.py writes it
#   pickles/{Oxford,MulRan,In-house}/                  the pickles, under the names InCloud's scripts
#                                                      write them (docs/real-data.md lists which
#                                                      script writes which file)
# Written by InCloud's generating_queries/: Oxford/generate_train.py (Oxford_train_queries.pickle),
# Oxford/generate_test.py (Oxford_evaluation_{database,query}.pickle), MulRan/generate_train.py
# ({DCC,Riverside}_train.pickle), MulRan/generate_test.py (<run>_evaluation_database.pickle, one per
# run), Inhouse/generate_train.py (In-house_train_queries.pickle) and Inhouse/generate_test.py
# ({business,residential,university}_evaluation_{database,query}.pickle); InCloud's own
# config/protocols/4-step.yaml uses these names. Submap paths inside the pickles are resolved
# under each environment's `root`, even when a pickle stores another machine's absolute path.
name: seq1
description: Oxford RobotCar -> MulRan DCC -> MulRan Riverside -> In-house
environments:
  - name: oxford
    root: benchmark_datasets
    train: pickles/Oxford/Oxford_train_queries.pickle
    evaluation:
      - name: oxford
        mode: multi-session
        database: pickles/Oxford/Oxford_evaluation_database.pickle
        query: pickles/Oxford/Oxford_evaluation_query.pickle
    thresholds: {positive: 10, negative: 50, true_neighbour: 25}
  - name: dcc
    root: MulRan
    train: pickles/MulRan/DCC_train.pickle
    evaluation:
      - {name: dcc_02, mode: single-session, database: pickles/MulRan/DCC_02_evaluation_database.pickle}
      - {name: dcc_03, mode: single-session, database: pickles/MulRan/DCC_03_evaluation_database.pickle}
    thresholds: {positive: 10, negative: 20, time_window: 90, revisit_radius: 10, false_positive_radius: 20}
  - name: riverside
    root: MulRan
    train: pickles/MulRan/Riverside_train.pickle
    evaluation:
      - {name: riverside_02, mode: single-session, database: pickles/MulRan/Riverside_02_evaluation_database.pickle}
      - {name: riverside_03, mode: single-session, database: pickles/MulRan/Riverside_03_evaluation_database.pickle}
    thresholds: {positive: 10, negative: 20, time_window: 90, revisit_radius: 10, false_positive_radius: 20}
  - name: inhouse
    root: benchmark_datasets
    train: pickles/In-house/In-house_train_queries.pickle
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
