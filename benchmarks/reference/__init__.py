"""An optional PyTorch/torchcde reference of the same models (`pip install -e
'.[reference]'`), used by the benchmarks for side-by-side figures."""
