"""From capture to training pairs: the features of eq. 5 and the dataset."""
