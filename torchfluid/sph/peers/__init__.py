"""Peer benchmarks: torchfluid against other SPH codes on one scene (``torchfluid bench peers``)."""
