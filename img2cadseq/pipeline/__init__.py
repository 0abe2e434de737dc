"""The product: an image, views, a scan or a point cloud in; ranked candidates, a STEP
file and its editable program out (`reconstructor`), and unconditional generation
(`unconditional`).

- `inputs`: reading images and point files, normalising a cloud;
- `candidates`: sampling, decoding, compiling, snapping, fitting and ranking candidates;
- `reconstructor`: the chain, assembled from a run's trained stages;
- `outputs`: STEP, DeepCAD JSON, CadQuery script, cloud and report;
- `options`: the sampler options the command line, sweeps and server share;
- `compile_check`: OCC validity of many programs on Ray tasks.
"""
