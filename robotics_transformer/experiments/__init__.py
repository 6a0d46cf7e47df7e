"""Experiments (floor 6, above ``train_lib`` and ``evaluation``): the comparison rows and
scales, running a row (train -> load -> evaluate -> time), one results cache, the table writers
and the benchmarks' row definitions; the training CLI's demo-set preparation."""
