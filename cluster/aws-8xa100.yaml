# Img2CADSeq on AWS with the Ray cluster launcher: Ray Train DDP on one 8xA100 node
# (p4d.24xlarge), Ray Data dataset preparation (CAD-220K) on autoscaled CPU nodes.
#
#   ray up -y cluster/aws-8xa100.yaml        # then see README.md, "On a cluster"
#
# Site-specific values (set them before `ray up`; tests/test_cluster_configs.py checks
# that the image and storage URI match cluster/kuberay/*.yaml):
#   123456789012.dkr.ecr.us-west-2.amazonaws.com   your ECR registry (image + docker login)
#   s3://my-img2cadseq-bucket/img2cadseq            IMG2CADSEQ_STORAGE, Ray Train's storage root
#   fs-0123456789abcdef0                            the EFS file system mounted at /shared
#   img2cadseq-ray-node                             the nodes' IAM instance profile
cluster_name: img2cadseq

# Ray 2.61 refuses to start a head without an auth token: `ray up` ships this machine's
# ~/.ray/auth_token (making one if missing) to every node, and the same file lets
# `ray job submit` from here talk to the cluster.
auth_mode: token

# 1 GPU node + up to 4 CPU nodes.
max_workers: 5
upscaling_speed: 1.0
# CPU nodes that finished their shards go after 10 idle minutes (the GPU node stays: min_workers).
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  # p4d capacity is per zone; EFS needs a mount target in each zone listed here.
  availability_zone: us-west-2a,us-west-2b
  # Terminate idle nodes instead of stopping them: a stopped p4d still pays for its EBS
  # and comes back with a stale container anyway.
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

# Every node runs the image the repo's Dockerfile builds (Ray, the package, jobs/);
# tag = <package version>-ray<Ray version>. Ray adds --gpus all where the host has GPUs.
docker:
  image: 123456789012.dkr.ecr.us-west-2.amazonaws.com/img2cadseq:0.1.0-ray2.61.0
  container_name: ray_container
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536
    # run folders and prepared data: the EFS mount of initialization_commands
    - -v /shared:/shared
    # Ray Train's storage_path root (checkpoints, results): read by the train jobs
    # (`--storage` overrides it), else they fall back to <run>/<stage>/ray on /shared
    - -e IMG2CADSEQ_STORAGE=s3://my-img2cadseq-bucket/img2cadseq

available_node_types:
  # Head: GCS, dashboard, job server, autoscaler and the job drivers. CPU 0 keeps Ray
  # tasks, actors and Train workers off it, so a busy head never slows the cluster.
  head:
    resources: {"CPU": 0}
    node_config:
      InstanceType: m6i.4xlarge   # 16 vCPU, 64 GiB
      # AWS's Deep Learning Base AMI (Ubuntu 22.04): NVIDIA driver, docker, the NVIDIA
      # container toolkit and the AWS CLI; resolved at launch from its public SSM parameter.
      ImageId: resolve:ssm:/aws/service/deeplearning/ami/x86_64/base-oss-nvidia-driver-gpu-ubuntu-22.04/latest/ami-id
      # S3 (IMG2CADSEQ_STORAGE), ECR pull, EC2 + iam:PassRole (the autoscaler), ssm:GetParameters (ImageId)
      IamInstanceProfile: {Name: img2cadseq-ray-node}
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200, VolumeType: gp3}

  # Ray Train DDP: 8 ranks x 1 A100 (the paper profile: --workers 8 --gpu).
  # min_workers 1: the train jobs check the worker group against the cluster's current
  # resources and refuse it when no GPU node is up, so this node stays while the
  # cluster lives (raise min/max together for 16-rank DDP on two nodes).
  gpu_8xa100:
    min_workers: 1
    max_workers: 1
    resources: {"CPU": 96, "GPU": 8}
    node_config:
      InstanceType: p4d.24xlarge  # 96 vCPU, 1152 GiB, 8 x A100 40 GB
      ImageId: resolve:ssm:/aws/service/deeplearning/ami/x86_64/base-oss-nvidia-driver-gpu-ubuntu-22.04/latest/ami-id
      IamInstanceProfile: {Name: img2cadseq-ray-node}
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 500, VolumeType: gp3}

  # Ray Data preparation (jobs/prepare_data.py): CPU-bound OCC builds and VTK renders.
  # Scaled from 0 by the autoscaler when the prepare job's actor pool asks for slots.
  cpu_data:
    min_workers: 0
    max_workers: 4
    resources: {"CPU": 64}
    node_config:
      InstanceType: c6i.16xlarge  # 64 vCPU, 128 GiB
      ImageId: resolve:ssm:/aws/service/deeplearning/ami/x86_64/base-oss-nvidia-driver-gpu-ubuntu-22.04/latest/ami-id
      IamInstanceProfile: {Name: img2cadseq-ray-node}
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200, VolumeType: gp3}

head_node_type: head

# Nothing to copy: the code is in the image, and `ray job submit --working-dir .` ships
# local edits per job. (`ray up` adds ~/.ray/auth_token here itself.)
file_mounts: {}

# On each host, before the container starts: mount EFS at /shared (every node sees the
# same run folders and prepared data; the security group of the EFS mount targets must
# allow NFS, TCP 2049, from the cluster's), then log docker in to ECR.
initialization_commands:
  - sudo apt-get -qq update && sudo apt-get -qq install -y nfs-common
  - >-
    sudo mkdir -p /shared && (mountpoint -q /shared ||
    sudo mount -t nfs4 -o nfsvers=4.1,rsize=1048576,wsize=1048576,hard,timeo=600,retrans=2,noresvport
    fs-0123456789abcdef0.efs.us-west-2.amazonaws.com:/ /shared) && sudo chmod 1777 /shared
  - >-
    aws ecr get-login-password --region us-west-2 |
    docker login --username AWS --password-stdin 123456789012.dkr.ecr.us-west-2.amazonaws.com

# In the container. The package is installed in the image (Dockerfile: pip install .);
# fail fast on a wrong or stale image rather than mid-job.
setup_commands:
  - >-
    python -c "import ray, img2cadseq, torch; assert ray.__version__ == '2.61.0', ray.__version__"
head_setup_commands: []
worker_setup_commands: []

head_start_ray_commands:
  - ray stop
  - >-
    ulimit -n 65536; ray start --head --port=6379 --object-manager-port=8076
    --autoscaling-config=~/ray_bootstrap_config.yaml --dashboard-host=0.0.0.0 --disable-usage-stats
worker_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076 --disable-usage-stats
