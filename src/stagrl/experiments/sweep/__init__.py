"""The evaluation sweep behind ``stagrl reproduce``, one job per module:

- ``plan``: which cells each table needs (one planner for every table), checked up front;
- ``cells``: the cell cache on disk and the shards that fill it (run on an executor of
  ``stagrl.experiments.distributed``);
- ``tables``: ``<table>.csv`` and ``<table>.md`` beside the paper's numbers;
- ``figures``: Figure 1 (training curves) and Figure 2 (attention trace);
- ``files``: checkpoint hashes and paths as the records name them.
"""
