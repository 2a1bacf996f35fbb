"""`selfdreamer-export`: a run's stored episodes out of our chunk store, in standard formats.

    episodes.py        the store's complete training episodes, one at a time, padded as the replay pads them
    minari_dataset.py  those episodes as a Minari dataset (the `export` extra: minari[hdf5])
    cli.py             selfdreamer-export minari RUN_LOGDIR --dataset-id ID [--padded | --kept] [--out DIR] [--force]
"""
