# The paper's Seq2: Oxford -> Hankou -> Campus -> In-house (larger domain gaps) (real data).
# Paths are relative to --data-root, a folder laid out as the public releases are:
#   benchmark_datasets/{oxford,inhouse_datasets}/...   submaps (.bin) of the PointNetVLAD release
#   Wuhan/{Hankou,Campus}/...                           submaps (.npy, 4096x3, unit ball)
#   pickles/{Oxford,Wuhan,In-house}/                    the pickles (docs/real-data.md lists which
#                                                       script writes which file)
# Oxford and In-house use the names InCloud's generating_queries/ scripts write (as seq1.yaml).
# The Wuhan names are the ones LifelongPR's generating_queries/Wuhan/generate_{train,test}.py write
# for its environments wh_hankou_origin and whu_campus_origin (<env>_train_queries.pickle,
# <env>_evaluation_{database,query}.pickle); `lifelongpr prepare --recipe wuhan --name
# wh_hankou_origin` writes the same names.
name: seq2
description: Oxford RobotCar -> Wuhan Hankou -> Wuhan Campus -> In-house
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
  - name: hankou
    root: Wuhan
    train: pickles/Wuhan/wh_hankou_origin_train_queries.pickle
    evaluation:
      - name: hankou
        mode: multi-session
        database: pickles/Wuhan/wh_hankou_origin_evaluation_database.pickle
        query: pickles/Wuhan/wh_hankou_origin_evaluation_query.pickle
    thresholds: {positive: 15, negative: 60, true_neighbour: 25}
  - name: campus
    root: Wuhan
    train: pickles/Wuhan/whu_campus_origin_train_queries.pickle
    evaluation:
      - name: campus
        mode: multi-session
        database: pickles/Wuhan/whu_campus_origin_evaluation_database.pickle
        query: pickles/Wuhan/whu_campus_origin_evaluation_query.pickle
    thresholds: {positive: 15, negative: 60, true_neighbour: 25}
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
