"""The product: an image, views, a scan or a point cloud in; ranked candidates, a STEP
file and its editable program out, by one chain of named steps (`chain`), and
unconditional generation (`unconditional`).

- `chain`: the chain's steps (prepare_cloud, sample, compile_and_rank, fit_best; the last,
  write_result, is `outputs.write_result`), run by the reconstructor and by the server;
- `inputs`: reading images and point files, normalising a cloud;
- `candidates`: one candidate compiled, measured, snapped, fitted; ranking; `Reconstruction`;
- `reconstructor`: the chain in one process, assembled from a run's trained stages;
- `outputs`: write_result: STEP, DeepCAD JSON, CadQuery script, mesh, cloud, report;
- `options`: the chain's options, with the one set of defaults the command line, the
  server, the sweeps and the evaluation share;
- `compile_check`: OCC validity of many programs on Ray tasks.
"""
