"""Reading the studio's training sets (``studio-dataset/1``, docs/dataset-format.md): the
memory-mapped reader, the training loader with the paper's augmentation, and per-frame
multi-view observations for the trackers."""
