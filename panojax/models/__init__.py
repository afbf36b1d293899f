"""Flax NNX networks: the coarse CoordNet, the spherical cascade stereo net, PanoDepth."""
