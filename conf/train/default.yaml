# The training loop's budget and bookkeeping. Every key and its default lives in
# tatd3/config.py (TrainConfig); `tatd3 train --help` prints them.
