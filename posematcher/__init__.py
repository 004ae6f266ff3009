"""posematcher: one-shot 6D object pose estimation by deep feature matching (PoseMatcher, ICCV 2023).

Subpackages: ``ops`` (kernels with torch references and autograd), ``nn`` (drop-in modules),
``model`` (the network), ``data`` (objects, renderer, BOP I/O), ``train``, ``eval``.
Importing posematcher sets no global torch flags.
"""

__version__ = "0.1.0"
