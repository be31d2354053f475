"""The application layer of fuseseg: training, evaluation, inference, benchmarks and the demo.

Modules: :mod:`.trainer` (the training loop), :mod:`.evaluate` and :mod:`.metrics` (IoU), :mod:`.checkpoint`
(safe, verified checkpoints in the :mod:`.tensorfile` format), :mod:`.atomic` (every output written atomically,
refused writes explained), :mod:`.run_folder` (run folders: guard and lock), :mod:`.distributed` (torchrun),
:mod:`.data` (data sets from a configuration), :mod:`.infer`, :mod:`.deploy` (``fuseseg export``), :mod:`.bench`,
:mod:`.allocator` (freed memory kept for CPU forward passes), :mod:`.rgb_lookup`, :mod:`.viz` (pictures),
:mod:`.demo` and :mod:`.geometry_demo` (``fuseseg demo``). The command line is :mod:`fuseseg.cli`.
"""
