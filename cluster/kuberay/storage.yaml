# Storage and identity shared by raycluster.yaml and rayjob.yaml (EKS; apply this first):
#   kubectl apply -f cluster/kuberay/storage.yaml
# Site-specific: the EFS file system id and the IAM role (IRSA) with access to the bucket
# of IMG2CADSEQ_STORAGE (s3://my-img2cadseq-bucket/img2cadseq in the Ray manifests).

# EFS through the EFS CSI driver, one access point per volume owned by the image's `ray`
# user (uid 1000, gid 100): the pods write as that user, and NFS ignores fsGroup.
apiVersion: storage.k8s.io/v1
kind: StorageClass
metadata:
  name: img2cadseq-efs
provisioner: efs.csi.aws.com
parameters:
  provisioningMode: efs-ap
  fileSystemId: fs-0123456789abcdef0
  directoryPerms: "0775"
  uid: "1000"
  gid: "100"
---
# /shared in every Ray pod: run folders (/shared/runs/<name>) and prepared data
# (/shared/data/...). ReadWriteMany: the head, the GPU pod and the CPU pods all mount it.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: img2cadseq-shared
spec:
  accessModes: [ReadWriteMany]
  storageClassName: img2cadseq-efs
  resources:
    requests:
      storage: 2Ti   # EFS is elastic: required by the API, not enforced
---
# The Ray pods' identity: IRSA gives them the role's S3 permissions, which Ray Train's
# storage (pyarrow's S3 filesystem) picks up from the standard AWS credential chain.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: img2cadseq-ray
  annotations:
    eks.amazonaws.com/role-arn: arn:aws:iam::123456789012:role/img2cadseq-ray-s3
