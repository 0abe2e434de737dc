# One training job on a cluster of its own (KubeRay >= 1.5.1): KubeRay creates the
# RayCluster below, submits the entrypoint when it is ready and deletes the cluster when
# the job ends. The run folder lives on the shared PVC, so it outlasts the cluster.
#   kubectl apply -f cluster/kuberay/storage.yaml     # once
#   kubectl apply -f cluster/kuberay/rayjob.yaml
#   kubectl get rayjob img2cadseq-diffusion-paper1 -w
# The diffusion stage reads <run>/tokens (encoded from --data when missing) and, when it
# exists, <run>/align/condition_bank.npz: train the earlier stages into the same run
# folder first (README.md, "On a cluster"). Edit the run name in metadata.name and --run together.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: img2cadseq-diffusion-paper1
spec:
  # The image's copy of jobs/ (Dockerfile WORKDIR /home/ray/img2cadseq); absolute paths on
  # the shared PVC because the driver runs on the head and the workers on the GPU pod.
  entrypoint: >-
    python /home/ray/img2cadseq/jobs/train_diffusion.py --run /shared/runs/paper1
    --data /shared/data/cad220k --profile paper --workers 8 --gpu
  # K8sJobMode (default): a submitter Job runs `ray job submit` and follows the logs.
  submissionMode: K8sJobMode
  shutdownAfterJobFinishes: true
  # keep the finished cluster 10 minutes for `kubectl logs` / the dashboard
  ttlSecondsAfterFinished: 600
  # A failed job is retried on a new cluster; rerunning into the same run folder (and the
  # same IMG2CADSEQ_STORAGE) resumes from the last checkpoint instead of starting over.
  backoffLimit: 2
  rayClusterSpec:
    rayVersion: "2.61.0"
    authOptions:
      mode: token
    headGroupSpec:
      serviceType: ClusterIP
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
    # Training only: the GPU group of raycluster.yaml, no data-prep CPU group.
    workerGroupSpecs:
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
                resources:
                  requests: {cpu: "90", memory: 1000Gi, nvidia.com/gpu: "8"}
                  limits: {cpu: "90", memory: 1000Gi, nvidia.com/gpu: "8"}
                volumeMounts:
                  - {name: shared, mountPath: /shared}
                  - {name: dshm, mountPath: /dev/shm}
            volumes:
              - name: shared
                persistentVolumeClaim: {claimName: img2cadseq-shared}
              - name: dshm
                emptyDir: {medium: Memory}
