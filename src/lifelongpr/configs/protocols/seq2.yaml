# The paper's Seq2: Oxford -> Hankou -> Campus -> In-house (larger domain gaps) (real data).
# Paths are relative to --data-root, a folder laid out as the public benchmark releases are:
#   benchmark_datasets/{oxford,inhouse_datasets}/...   submaps (.bin) as the PointNetVLAD release has them
#   Wuhan/{Hankou,Campus}/...                           submaps (.npy, 4096x3, unit ball)
#   pickles/                                            training and evaluation pickles
# Pickle names follow the PointNetVLAD scripts (Oxford, In-house) and the MulRan scripts of the
# InCloud release; rename them here if yours differ. Submap paths inside the pickles are resolved
# under each environment's `root`, even when the pickle stores a foreign absolute path.
name: seq2
description: Oxford RobotCar -> Wuhan Hankou -> Wuhan Campus -> In-house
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
  - name: hankou
    root: Wuhan
    train: pickles/Wuhan/hankou_training_queries.pickle
    evaluation:
      - name: hankou
        mode: multi-session
        database: pickles/Wuhan/hankou_evaluation_database.pickle
        query: pickles/Wuhan/hankou_evaluation_query.pickle
    thresholds: {positive: 15, negative: 60, true_neighbour: 25}
  - name: campus
    root: Wuhan
    train: pickles/Wuhan/campus_training_queries.pickle
    evaluation:
      - name: campus
        mode: multi-session
        database: pickles/Wuhan/campus_evaluation_database.pickle
        query: pickles/Wuhan/campus_evaluation_query.pickle
    thresholds: {positive: 15, negative: 60, true_neighbour: 25}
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
