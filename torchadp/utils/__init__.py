"""The lowest layer: checks at the public boundary, atomic files, threads, indices.

Its modules import torch and the standard library only, never another room of torchadp.
"""
