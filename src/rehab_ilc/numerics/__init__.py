"""The ground floor every compiled module stands on: how kernels are compiled (:mod:`.jit`),
whole-array fills and copies for compiled code (:mod:`.buffers`) and numpy's default random
stream drawn from a state array (:mod:`.random`). It imports nothing of the package."""
