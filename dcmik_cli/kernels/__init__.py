"""The compiled kernels, the lowest layer above the package's core: the gated cells' step kernels
(``fastcell.cpp``) and the serial-chain kinematics with the exact and lm loops (``fastkin.cpp``, as a torch
extension and as a plain C library without torch, whose C interface is ``dcmik.h``; ``gated_kernels.h`` the
step kernels both sources share), each built once per machine and loaded through a cache
that rebuilds a damaged library. Each returns ``None`` where it cannot be built, and the layers above run
their pure-torch twins to the same results. Imports nothing from dcmik but the core
(``errors``, ``lazytorch``, ``io``, ``limits``)."""
