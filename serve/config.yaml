# Ray Serve config for the batch-reconstruction endpoint:
#   serve run serve/config.yaml                         (from the repo root)
#   img2cadseq serve --checkpoint RUN [--port P]        (the same application)
# Everything the application reads is under `args` (serve/settings.py checks every key).
# On 2 CPUs the replicas' fractional CPUs add up to 2; on a cluster raise num_cpus, the
# replica counts and the autoscaling bounds, and put results.dir on storage every node sees.
proxy_location: HeadOnly
http_options:
  host: 127.0.0.1          # 0.0.0.0 to accept connections from other machines
  port: 8000

applications:
  - name: img2cadseq
    route_prefix: /
    import_path: serve.app:build_app
    args:
      run: ""              # the trained run folder served (relative to where `serve run` starts);
                           # "": the model shipped in img2cadseq/pretrained/cpu
      sampler:              # the chain's options (img2cadseq/pipeline/options.py, as `reconstruct`'s); left out: its default
        candidates: 4       # a request's default (its `candidates` field, up to limits.max_candidates)
        steps: 10           # reverse diffusion steps: the fewest within 5% of 100 steps' mean Chamfer (bench_serve.py)
        truncation: 0.8
        guidance: 1.0
        rank_points: 2048
        snap: true          # snap each candidate's near-relations exact (kept if valid and Chamfer <= 1.02x); a request's snap=false wins
        snap_tolerance: 0.005
        fit: true           # fit the best candidates' dimensions to the cloud (kept if valid and closer); a request's fit=false wins
        fit_candidates: 2
        fit_budget_s: 5.0   # per fitted candidate: a limit for the slow case (a fit within it is deterministic)
        compile_timeout_s: 20   # per candidate part; a hung compile is killed
        picture: true       # an image's candidates measured against the picture (camera, IoU, the outline the page draws)
        picture_iou_weight: 0.0       # ... and ranked by it: off, as validation chose (docs/picture.md)
        picture_outline_weight: 0.0
        picture_fit_weight: 0.0       # the fit's pull onto the picture: off (docs/picture.md)
      limits:
        max_upload_bytes: 20000000      # per file
        max_body_bytes: 100000000       # per request (a batch of files)
        max_pixels: 40000000            # decoded image size (decompression bombs)
        max_triangles: 2000000          # a scan (mesh) over this is refused from its header
        max_batch_files: 64
        max_candidates: 16
        max_steps: 100
        request_timeout_s: 120
        max_inflight: 32                # requests (batch items) in progress; then 429 + Retry-After
      results:
        dir: serve_results              # one folder per request id
        max_age_s: 86400
        max_bytes: 2000000000
      deployments:
        Ingress:
          num_cpus: 0.1
          num_replicas: 1
          max_ongoing_requests: 256
        PredictClouds:
          num_cpus: 0.2
          num_replicas: 1
          max_batch_size: 16
          batch_wait_timeout_s: 0.02
          torch_threads: 1
        Sampler:
          num_cpus: 0.5
          num_replicas: 1
          max_batch_size: 16
          batch_wait_timeout_s: 0.05
          torch_threads: 2
        CompileRank:
          num_cpus: 0.3
          max_ongoing_requests: 1       # one part at a time per replica (its OCC child process)
          # a fixed pool on 2 CPUs; on a cluster the pool scales with the queue
          autoscaling_config:
            min_replicas: 2
            initial_replicas: 2
            max_replicas: 2             # e.g. 64 on a cluster of CPU nodes
            target_ongoing_requests: 1
