"""The run time: the batched controller, the network's fast pass and compiled kernels, clips, retargeting, export."""
