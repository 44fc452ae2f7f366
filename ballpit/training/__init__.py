"""Training the occupancy network: not a stage, so outside the pipeline.

`shapes` builds the training set (partial clouds of the container library's train split, seen by
the world's cameras, with occupancy samples), `lndf` trains the network on it, `synthetic` makes
smooth procedural shapes with exact occupancy for tests and benchmarks.
"""
