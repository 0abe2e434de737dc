"""The cluster configs (cluster/aws-8xa100.yaml, cluster/kuberay/*.yaml, Dockerfile,
README.md's "On a cluster"), checked offline: no Ray started, no cloud, no Docker daemon.

- the launcher YAML against the JSON schema inside the installed ray package and against
  Ray's own validator (what `ray up` runs before it touches AWS);
- what a user would trip over: image tags and `rayVersion`s without the installed Ray
  version, GPU counts that disagree, CPU/memory requests != limits != num-cpus, pods
  bigger than their instance type, a missing storage variable or /shared volume, site
  values (registry, bucket, EFS id, region) that differ between files, and job commands
  (the RayJob's entrypoint, every command in README.md's "On a cluster") whose options the job
  scripts would reject.

No kubectl check: `kubectl apply|create --dry-run=client` (kubectl 1.32) still asks an API
server for the kinds ("couldn't get current server API group list") and fails without one.
"""
from __future__ import annotations

import ast
import contextlib
import copy
import io
import json
import os
import re
import shlex
import sys
import tomllib

import jsonschema
import pytest
import ray
import yaml
from conftest import REPO

LAUNCHER = REPO / "cluster" / "aws-8xa100.yaml"
KUBERAY = REPO / "cluster" / "kuberay"
DOCKERFILE = REPO / "Dockerfile"
README = REPO / "docs" / "cluster.md"  # the manual's "On a cluster" (moved from README.md)


def cluster_section() -> str:
    """README.md's "On a cluster" section (up to the next top-level heading)."""
    text = README.read_text()
    start = text.index("## On a cluster")
    end = text.find("\n## ", start + 1)
    return text[start:end if end != -1 else len(text)]


STORAGE_ENV = "IMG2CADSEQ_STORAGE"
SHARED = "/shared"

# The instance types the configs name: (vCPUs, GPUs, memory GiB), from AWS's specs.
INSTANCES = {
    "m6i.4xlarge": (16, 0, 64),
    "p4d.24xlarge": (96, 8, 1152),
    "c6i.16xlarge": (64, 0, 128),
}
K8S_INSTANCE_LABEL = "node.kubernetes.io/instance-type"


def _load(path):
    with open(path) as f:
        return yaml.safe_load(f)


def _load_all(path):
    with open(path) as f:
        return [d for d in yaml.safe_load_all(f) if d]


@pytest.fixture(scope="module")
def launcher():
    return _load(LAUNCHER)


@pytest.fixture(scope="module")
def raycluster():
    (doc,) = _load_all(KUBERAY / "raycluster.yaml")
    assert doc["apiVersion"] == "ray.io/v1" and doc["kind"] == "RayCluster"
    return doc


@pytest.fixture(scope="module")
def rayjob():
    (doc,) = _load_all(KUBERAY / "rayjob.yaml")
    assert doc["apiVersion"] == "ray.io/v1" and doc["kind"] == "RayJob"
    return doc


@pytest.fixture(scope="module")
def storage():
    return {d["kind"]: d for d in _load_all(KUBERAY / "storage.yaml")}


@pytest.fixture(scope="module")
def dockerfile():
    return _dockerfile_instructions(DOCKERFILE.read_text())


def _cluster_specs(raycluster, rayjob):
    return {"raycluster.yaml": raycluster["spec"], "rayjob.yaml": rayjob["spec"]["rayClusterSpec"]}


def _groups(spec):
    """(name, group spec, is_head) of a RayCluster spec's head and worker groups."""
    yield "head", spec["headGroupSpec"], True
    for g in spec.get("workerGroupSpecs", []):
        yield g["groupName"], g, False


def _ray_containers(raycluster, rayjob):
    """(where, group, container, pod spec): KubeRay runs Ray in each pod's first container."""
    for fname, spec in _cluster_specs(raycluster, rayjob).items():
        for name, group, is_head in _groups(spec):
            pod = group["template"]["spec"]
            yield f"{fname}:{name}", group, pod["containers"][0], pod, is_head


def _cpu(q) -> float:
    q = str(q)
    return float(q[:-1]) / 1000 if q.endswith("m") else float(q)


def _gib(q) -> float:
    units = {"Ki": 2**-20, "Mi": 2**-10, "Gi": 1, "Ti": 2**10, "K": 1e3 / 2**30, "M": 1e6 / 2**30,
             "G": 1e9 / 2**30, "T": 1e12 / 2**30}
    m = re.fullmatch(r"([0-9.]+)([A-Za-z]*)", str(q))
    assert m and (m.group(2) in units or not m.group(2)), f"memory quantity {q!r}"
    return float(m.group(1)) * units.get(m.group(2), 2**-30)


def _dockerfile_instructions(text: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined and comments dropped."""
    out, buf = [], ""
    for line in text.splitlines():
        if not buf and (not line.strip() or line.lstrip().startswith("#")):
            continue
        if line.rstrip().endswith("\\"):
            buf += line.rstrip()[:-1] + " "
            continue
        buf += line
        word, _, rest = buf.strip().partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    return out


def _docker_args(instructions) -> dict:
    return dict(a.split("=", 1) for k, a in instructions if k == "ARG" and "=" in a)


def _image_tag(ref: str) -> str:
    return ref.rsplit("/", 1)[-1].split(":", 1)[1]


# --- the launcher YAML: Ray's schema and validator ---------------------------------

def test_launcher_yaml_matches_rays_schema(launcher):
    schema_path = os.path.join(os.path.dirname(ray.__file__), "autoscaler", "ray-schema.json")
    with open(schema_path) as f:
        schema = json.load(f)
    jsonschema.validate(launcher, schema)


def test_launcher_yaml_passes_rays_validator(launcher):
    """What `ray up` does before it reaches AWS: merge the provider's defaults
    (prepare_config), then validate (Ray's checks beyond the schema: head type, min/max
    workers). Then no default command of defaults.yaml may be left in: its setup_commands
    install a Ray nightly wheel."""
    from ray.autoscaler._private.util import prepare_config, validate_config
    config = prepare_config(copy.deepcopy(launcher))
    validate_config(config)
    commands = [c for key in ("initialization_commands", "setup_commands", "head_setup_commands",
                              "worker_setup_commands", "head_start_ray_commands", "worker_start_ray_commands")
                for c in config[key]]
    assert not [c for c in commands if "ray-wheels" in c or "anaconda3/envs" in c], commands


def test_launcher_node_types_fit_their_instances(launcher):
    for name, node in launcher["available_node_types"].items():
        itype = node["node_config"]["InstanceType"]
        assert itype in INSTANCES, f"{name}: add {itype}'s vCPUs/GPUs/GiB to INSTANCES"
        cpus, gpus, _ = INSTANCES[itype]
        res = node["resources"]
        assert res.get("CPU", cpus) <= cpus, f"{name}: {res} on {itype} ({cpus} vCPUs)"
        assert res.get("GPU", 0) == gpus, f"{name}: {res} on {itype} ({gpus} GPUs)"
    head = launcher["available_node_types"][launcher["head_node_type"]]
    assert head["resources"].get("CPU") == 0 and not head["resources"].get("GPU"), \
        "the head keeps tasks and Train workers off it (resources: {CPU: 0})"


# --- Ray versions and the image --------------------------------------------------------

def _all_images(launcher, raycluster, rayjob) -> dict[str, str]:
    images = {f"launcher docker.{k}": launcher["docker"][k]
              for k in ("image", "head_image", "worker_image") if k in launcher["docker"]}
    for node, cfg in launcher["available_node_types"].items():
        if "worker_image" in cfg.get("docker", {}):
            images[f"launcher {node}"] = cfg["docker"]["worker_image"]
    for where, _, container, pod, _ in _ray_containers(raycluster, rayjob):
        images[where] = container["image"]
        for c in pod.get("containers", [])[1:] + pod.get("initContainers", []):
            images[f"{where}:{c['name']}"] = c["image"]
    return images


def test_images_carry_the_installed_ray_version(launcher, raycluster, rayjob, dockerfile):
    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    images = _all_images(launcher, raycluster, rayjob)
    assert len(set(images.values())) == 1, f"one image everywhere: {images}"
    tag = _image_tag(next(iter(images.values())))
    assert tag == f"{version}-ray{ray.__version__}", f"tag {tag!r}: want <package version>-ray<ray version>"

    for fname, spec in _cluster_specs(raycluster, rayjob).items():
        assert spec["rayVersion"] == ray.__version__, fname

    args = _docker_args(dockerfile)
    assert args.get("RAY_VERSION") == ray.__version__, f"Dockerfile ARG RAY_VERSION={args.get('RAY_VERSION')}"
    (base,) = [a for k, a in dockerfile if k == "FROM"]
    base = base.replace("${RAY_VERSION}", args["RAY_VERSION"]).replace("$RAY_VERSION", args["RAY_VERSION"])
    py = f"py{sys.version_info.major}{sys.version_info.minor}"
    assert re.fullmatch(rf"rayproject/ray:{re.escape(ray.__version__)}-{py}-(gpu|cu\d+)", base), base

    pins = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    assert any(re.fullmatch(rf"ray\[[^\]]*\]=={re.escape(ray.__version__)}", p) for p in pins), pins
    # the launcher's setup check asserts the same version
    assert any(f"'{ray.__version__}'" in c for c in launcher["setup_commands"]), launcher["setup_commands"]


def test_dockerfile_installs_the_package_from_pyproject(dockerfile):
    copies = [a.split() for k, a in dockerfile if k == "COPY"]
    sources = {s for c in copies for s in c[:-1] if not s.startswith("--")}
    assert "pyproject.toml" in sources, "COPY pyproject.toml: `pip install .` reads it"
    for src in sources:
        assert (REPO / src).exists(), f"COPY {src}: not in the repo"
    for needed in ("img2cadseq", "serve", "jobs", "README.md"):  # packages, job scripts, the readme pyproject names
        assert needed in sources, f"COPY {needed}"
    runs = [a for k, a in dockerfile if k == "RUN"]
    pip = [r for r in runs if "pip install" in r]
    assert pip and any("." in shlex.split(r.split("pip install", 1)[1].split("&&")[0]) for r in pip), pip
    text = " ".join(runs)
    assert "whl/cpu" not in text and "+cpu" not in text, "no CPU torch in the GPU image"

    ignored = {line.strip().rstrip("/") for line in (REPO / ".dockerignore").read_text().splitlines()
               if line.strip() and not line.startswith("#")}
    assert {".venv", "runs", "data", ".git"} <= ignored, ignored
    assert not sources & ignored, f"copied but ignored: {sources & ignored}"


# --- GPUs, CPUs, memory ------------------------------------------------------------

def _gpu_group(spec):
    groups = [g for _, g, head in _groups(spec) if not head
              and "nvidia.com/gpu" in g["template"]["spec"]["containers"][0]["resources"].get("limits", {})]
    assert len(groups) == 1, "one GPU worker group"
    return groups[0]


def test_gpu_counts_agree(launcher, raycluster, rayjob):
    from img2cadseq.train.config import diffusion_profile
    gpu_types = {k: v for k, v in launcher["available_node_types"].items() if v["resources"].get("GPU")}
    assert len(gpu_types) == 1, gpu_types
    (gpu_node,) = gpu_types.values()
    gpus = gpu_node["resources"]["GPU"]
    for fname, spec in _cluster_specs(raycluster, rayjob).items():
        group = _gpu_group(spec)
        res = group["template"]["spec"]["containers"][0]["resources"]
        assert int(res["limits"]["nvidia.com/gpu"]) == int(res["requests"]["nvidia.com/gpu"]) == gpus, fname
        assert int(group["rayStartParams"].get("num-gpus", gpus)) == gpus, fname
        # the train jobs refuse a worker group the cluster's *current* GPUs cannot hold
        # (check_fits): a GPU group that scales from 0 would fail every train job
        assert group["minReplicas"] == group["replicas"] == group["maxReplicas"] >= 1, fname
    assert gpu_node["min_workers"] >= 1, "min_workers >= 1: the train jobs check the GPUs that are up"
    # the paper profile's DDP group fits the one GPU node
    res = diffusion_profile("paper").resources
    assert res.use_gpu and res.num_workers <= gpus, res
    assert res.num_workers * res.cpus_per_worker <= gpu_node["resources"]["CPU"], res


def test_ray_containers_request_what_they_limit(raycluster, rayjob):
    for where, group, container, pod, is_head in _ray_containers(raycluster, rayjob):
        res = container["resources"]
        assert res["requests"] == res["limits"], f"{where}: requests {res['requests']} != limits {res['limits']}"
        assert {"cpu", "memory"} <= set(res["limits"]), where
        cpus = _cpu(res["limits"]["cpu"])
        num_cpus = group["rayStartParams"].get("num-cpus")
        if is_head:
            assert num_cpus == "0", f"{where}: num-cpus 0 keeps tasks off the head, as the launcher's head"
        else:
            assert num_cpus is not None and float(num_cpus) == cpus, \
                f"{where}: rayStartParams num-cpus {num_cpus} != cpu limit {cpus}"
        itype = pod.get("nodeSelector", {}).get(K8S_INSTANCE_LABEL)
        if itype:
            assert itype in INSTANCES, f"{where}: add {itype} to INSTANCES"
            vcpus, gpus, gib = INSTANCES[itype]
            # below the node's size: kubelet, the system and daemonsets keep some of it
            assert cpus < vcpus and _gib(res["limits"]["memory"]) < gib, f"{where} on {itype}"
            assert int(res["limits"].get("nvidia.com/gpu", 0)) == gpus, f"{where} on {itype}"
        elif not is_head:
            pytest.fail(f"{where}: no {K8S_INSTANCE_LABEL} nodeSelector")


def test_rayjob_cluster_matches_raycluster(raycluster, rayjob):
    """The RayJob repeats the RayCluster's head and GPU group: they must not drift."""
    a, b = raycluster["spec"], rayjob["spec"]["rayClusterSpec"]
    for key in ("rayVersion", "authOptions", "headGroupSpec"):
        assert a[key] == b[key], key
    assert _gpu_group(a) == _gpu_group(b)
    assert a["authOptions"]["mode"] == "token", "Ray 2.61 refuses to start without a token"


# --- storage and site values -------------------------------------------------------

def _launcher_env(launcher) -> dict[str, str]:
    env = {}
    for opt in launcher["docker"]["run_options"]:
        words = shlex.split(opt)
        for flag, val in zip(words, words[1:]):
            if flag in ("-e", "--env") and "=" in val:
                k, v = val.split("=", 1)
                env[k] = v
    return env


def test_storage_is_set_everywhere(launcher, raycluster, rayjob, storage):
    uris = {"launcher": _launcher_env(launcher).get(STORAGE_ENV)}
    for where, _, container, pod, _ in _ray_containers(raycluster, rayjob):
        uris[where] = {e["name"]: e.get("value") for e in container.get("env", [])}.get(STORAGE_ENV)
        # /shared from the ReadWriteMany claim of storage.yaml
        mounts = {m["mountPath"]: m["name"] for m in container.get("volumeMounts", [])}
        assert SHARED in mounts, f"{where}: no {SHARED} mount"
        volume = {v["name"]: v for v in pod["volumes"]}[mounts[SHARED]]
        assert volume["persistentVolumeClaim"]["claimName"] == storage["PersistentVolumeClaim"]["metadata"]["name"], where
        assert pod.get("serviceAccountName") == storage["ServiceAccount"]["metadata"]["name"], \
            f"{where}: the ServiceAccount of storage.yaml (S3 credentials)"
    assert len(set(uris.values())) == 1, f"{STORAGE_ENV} differs or is missing: {uris}"
    assert next(iter(uris.values())).startswith("s3://"), uris

    pvc = storage["PersistentVolumeClaim"]
    assert pvc["spec"]["accessModes"] == ["ReadWriteMany"], "every pod mounts /shared"
    assert pvc["spec"]["storageClassName"] == storage["StorageClass"]["metadata"]["name"]
    assert any(f"-v {SHARED}:{SHARED}" in o for o in launcher["docker"]["run_options"]), "launcher: /shared into the container"
    assert any(f" {SHARED}" in c and "mount" in c for c in launcher["initialization_commands"]), "launcher: mount /shared"


def test_site_values_agree(launcher, storage):
    """The registry, EFS id and region appear in several places: one value each."""
    region = launcher["provider"]["region"]
    registry = launcher["docker"]["image"].split("/", 1)[0]
    init = " ".join(launcher["initialization_commands"])
    assert f"--region {region}" in init and f"--password-stdin {registry}" in init, "docker login to the image's registry"
    assert re.fullmatch(rf"\d+\.dkr\.ecr\.{re.escape(region)}\.amazonaws\.com", registry), registry
    fs = storage["StorageClass"]["parameters"]["fileSystemId"]
    assert f"{fs}.efs.{region}.amazonaws.com:/ {SHARED}" in init, f"launcher mounts EFS {fs} in {region}"
    assert launcher["provider"]["availability_zone"].startswith(region)
    account = registry.split(".", 1)[0]
    role = storage["ServiceAccount"]["metadata"]["annotations"]["eks.amazonaws.com/role-arn"]
    assert role.startswith(f"arn:aws:iam::{account}:role/"), role


# --- job commands: the RayJob's entrypoint and README.md ("On a cluster") ---------------------

@pytest.fixture(scope="module")
def cli_parser():
    from img2cadseq.cli import build_parser
    return build_parser()


def _job_prefix(script) -> list[str]:
    """The subcommand a jobs/*.py script hands to img2cadseq.cli.main: main([..., *argv])."""
    tree = ast.parse(script.read_text())
    for node in ast.walk(tree):
        if (isinstance(node, ast.Call) and getattr(node.func, "id", None) == "main" and node.args
                and isinstance(node.args[0], ast.List)):
            elts = node.args[0].elts
            if elts and isinstance(elts[-1], ast.Starred):
                return [ast.literal_eval(e) for e in elts[:-1]]
    pytest.fail(f"{script}: not a `main([..., *sys.argv[1:]])` job script; check its options another way")


def _parse_job(cli_parser, argv: list[str], where: str):
    """argv = ["python", "<script>", args...]: the script's own options must take args."""
    assert argv[0] == "python" and len(argv) >= 2, f"{where}: {argv}"
    script = argv[1]
    app = _app_dir()
    if script.startswith(app + "/"):
        script = script[len(app) + 1:]
    path = REPO / script
    assert script.startswith("jobs/") and path.is_file(), f"{where}: {argv[1]} is not a job script"
    args = argv[2:]
    assert "--help" not in args and "-h" not in args, where
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return cli_parser.parse_args(_job_prefix(path) + args)
    except SystemExit:
        pass
    pytest.fail(f"{where}: {shlex.join(argv)}\n{err.getvalue()}", pytrace=False)


def _app_dir() -> str:
    """The image's WORKDIR, where the Dockerfile copies jobs/."""
    workdirs = [a for k, a in _dockerfile_instructions(DOCKERFILE.read_text()) if k == "WORKDIR"]
    return workdirs[-1].rstrip("/")


def test_rayjob_entrypoint_parses(cli_parser, rayjob, launcher):
    argv = shlex.split(rayjob["spec"]["entrypoint"])
    args = _parse_job(cli_parser, argv, "rayjob.yaml entrypoint")
    assert argv[1].startswith(_app_dir() + "/jobs/"), "absolute path into the image: no upload in a RayJob"
    assert args.run.startswith(SHARED + "/") and (args.data is None or args.data.startswith(SHARED + "/")), \
        "the run folder must be on the shared volume: the driver and the workers are on different pods"
    gpus = _gpu_group(rayjob["spec"]["rayClusterSpec"])["template"]["spec"]["containers"][0]["resources"]
    assert args.use_gpu and args.workers == int(gpus["limits"]["nvidia.com/gpu"]), "one rank per GPU of the GPU pod"
    assert rayjob["spec"]["shutdownAfterJobFinishes"] is True


def _readme_commands() -> list[str]:
    """The logical lines (backslash continuations joined) of the code blocks of README.md's "On a cluster"."""
    lines, block, buf = [], False, ""
    for line in cluster_section().splitlines():
        if line.startswith("```"):
            block = not block
            continue
        if not block:
            continue
        if line.rstrip().endswith("\\"):
            buf += line.rstrip()[:-1] + " "
            continue
        lines.append(buf + line)
        buf = ""
    return lines


def test_readme_job_commands_parse(cli_parser):
    jobs = 0
    for line in _readme_commands():
        words = shlex.split(line, comments=True)
        for i, w in enumerate(words):
            if w == "python" and i + 1 < len(words) and "jobs/" in words[i + 1]:
                end = next((j for j in range(i, len(words)) if words[j] in ("&&", "||", "|", ";", "&")), len(words))
                _parse_job(cli_parser, words[i:end], f"README.md, On a cluster: {line.strip()[:60]}")
                jobs += 1
                if "submit" in words[:i]:
                    assert "--address" in words[:i], line
                    if not words[i + 1].startswith("/"):
                        assert "--working-dir" in words[:i], f"a relative job path needs --working-dir: {line}"
    assert jobs >= 5, f"found {jobs} job commands in the README's On a cluster section"


def test_readme_names_the_real_files():
    text = cluster_section()
    for ref in set(re.findall(r"cluster/[\w./-]+\.ya?ml", text)):
        assert (REPO / ref).is_file(), ref
