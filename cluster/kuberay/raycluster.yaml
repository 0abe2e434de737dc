# A long-lived Img2CADSeq cluster on Kubernetes (KubeRay >= 1.5.1, for authOptions):
# head + one 8xA100 pod for Ray Train DDP + autoscaled CPU pods for Ray Data preparation.
#   kubectl apply -f cluster/kuberay/storage.yaml -f cluster/kuberay/raycluster.yaml
# then `ray job submit` through a port-forward of the head's dashboard (README.md, "On a cluster").
# Sizes assume EKS nodes p4d.24xlarge (GPU) and c6i.16xlarge (CPU); requests = limits,
# below each node's allocatable, so each pod gets a node to itself.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: img2cadseq
spec:
  rayVersion: "2.61.0"
  # Ray 2.61 needs a token: KubeRay makes a Secret and gives it to every Ray container.
  # `ray job submit` needs it too: `kubectl exec <head pod> -- ray get-auth-token` prints
  # it (README.md, "On a cluster").
  authOptions:
    mode: token
  # The CPU group scales 0..4 on Ray Data's demand; the GPU group is pinned (min = max).
  enableInTreeAutoscaling: true
  autoscalerOptions:
    upscalingMode: Default
    idleTimeoutSeconds: 600
  headGroupSpec:
    serviceType: ClusterIP
    # num-cpus 0: no tasks, actors or Train workers on the head (the job drivers still
    # run here), as the cluster launcher's head with resources {"CPU": 0}.
    rayStartParams:
      num-cpus: "0"
    template:
      spec:
        serviceAccountName: img2cadseq-ray
        containers:
          - name: ray-head
            image: 123456789012.dkr.ecr.us-west-2.amazonaws.com/img2cadseq:0.1.0-ray2.61.0
            env:
              - name: IMG2CADSEQ_STORAGE
                value: s3://my-img2cadseq-bucket/img2cadseq
            resources:
              requests: {cpu: "8", memory: 32Gi}
              limits: {cpu: "8", memory: 32Gi}
            ports:
              - {containerPort: 6379, name: gcs-server}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
            volumeMounts:
              - {name: shared, mountPath: /shared}
        volumes:
          - name: shared
            persistentVolumeClaim: {claimName: img2cadseq-shared}
  workerGroupSpecs:
    # Ray Train DDP: 8 ranks x 1 A100 (--profile paper / --workers 8 --gpu). Pinned at 1:
    # the train jobs refuse a worker group the cluster's current GPUs cannot hold, so the
    # GPU pod must be up before a job starts (raise all three for 16-rank DDP).
    - groupName: gpu-8xa100
      replicas: 1
      minReplicas: 1
      maxReplicas: 1
      rayStartParams:
        num-cpus: "90"
        num-gpus: "8"
      template:
        spec:
          serviceAccountName: img2cadseq-ray
          nodeSelector:
            node.kubernetes.io/instance-type: p4d.24xlarge
          tolerations:
            - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
          containers:
            - name: ray-worker
              image: 123456789012.dkr.ecr.us-west-2.amazonaws.com/img2cadseq:0.1.0-ray2.61.0
              env:
                - name: IMG2CADSEQ_STORAGE
                  value: s3://my-img2cadseq-bucket/img2cadseq
              # p4d.24xlarge: 96 vCPU, 1152 GiB; the rest is for kubelet and daemonsets
              resources:
                requests: {cpu: "90", memory: 1000Gi, nvidia.com/gpu: "8"}
                limits: {cpu: "90", memory: 1000Gi, nvidia.com/gpu: "8"}
              volumeMounts:
                - {name: shared, mountPath: /shared}
                # NCCL and Ray's object store use /dev/shm; the container default is 64 MB.
                # Its pages count against the pod's memory limit.
                - {name: dshm, mountPath: /dev/shm}
          volumes:
            - name: shared
              persistentVolumeClaim: {claimName: img2cadseq-shared}
            - name: dshm
              emptyDir: {medium: Memory}
    # Ray Data preparation (jobs/prepare_data.py): CPU-bound OCC builds and VTK renders.
    - groupName: cpu-data
      replicas: 0
      minReplicas: 0
      maxReplicas: 4
      rayStartParams:
        num-cpus: "60"
      template:
        spec:
          serviceAccountName: img2cadseq-ray
          nodeSelector:
            node.kubernetes.io/instance-type: c6i.16xlarge
          containers:
            - name: ray-worker
              image: 123456789012.dkr.ecr.us-west-2.amazonaws.com/img2cadseq:0.1.0-ray2.61.0
              env:
                - name: IMG2CADSEQ_STORAGE
                  value: s3://my-img2cadseq-bucket/img2cadseq
              # c6i.16xlarge: 64 vCPU, 128 GiB
              resources:
                requests: {cpu: "60", memory: 110Gi}
                limits: {cpu: "60", memory: 110Gi}
              volumeMounts:
                - {name: shared, mountPath: /shared}
          volumes:
            - name: shared
              persistentVolumeClaim: {claimName: img2cadseq-shared}
