"""Pure Warp kernels, one module per physics concern; imported as ``warpmedyan.kernels``.

No I/O and no state here: every kernel takes its inputs first and its outputs last. Each generic kernel
is instantiated for float32 and float64 when its module is imported (:func:`overload_precisions`), so
a module compiles once per process and never again after its first launch.
"""
