"""Several Ray nodes on one machine (`ray.cluster_utils.Cluster`, started once for the
module): a training stage whose two workers run on different nodes, the prepare job's
shards built on several nodes, and what a node that crashes mid-run costs each of them
(nothing: training resumes from its last checkpoint, the prepare job builds the lost
shards again on the nodes left, in the same run).

The cluster: a head node with no CPU (the driver, Ray Train's controller and the
dashboard live there, as on a real cluster) and three worker nodes of 1 CPU each. A
"crash" SIGKILLs every process of a worker node (raylet, its workers and their
children) from a thread while the job runs; the two nodes left can place the job's
workers, and a node of the same size replaces the lost one before the next test (as
an autoscaler would; cluster_utils cannot add a node from a thread). The head's failure detector is tightened (a node that stops answering is
declared dead in about 5 s rather than about 20 s) to keep the module short.

Ports and folders, so that the cluster can run beside other Ray instances on the
machine: the dashboard and the head's dashboard agent get free ports (any other Ray
instance already holds the agent's default, 52365), the worker nodes' agents random
ones (cluster_utils), and RAY_TMPDIR sends the nodes' session folders and the cluster's
address file to a folder of this module instead of /tmp/ray (where a bare `ray.init()`
elsewhere on the machine would find it). Token authentication is off (no token is
written to ~/.ray). Teardown ends every process the cluster started, whatever the tests
did, and checks that none is left.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from conftest import REPO, start_private_ray
from test_cluster_job import _write_tokens

from img2cadseq.config import DataResources, PrepareConfig, RecordConfig
from img2cadseq.data.prepare import prepare
from img2cadseq.data.sources import list_items
from img2cadseq.ray_session import free_port
from img2cadseq.train.config import apply_overrides, diffusion_profile
from img2cadseq.train.diffusion_stage import train_diffusion

pytestmark = pytest.mark.slow

WORKER_NODES = 3
# the head's failure detector: a node whose raylet stopped answering is dead after 5 missed
# checks 1 s apart (defaults: 3 s apart, about 20 s in all); a slow but live raylet gets
# the default 10 s a check before it counts as missed
FAST_FAILURE_DETECTION = {"health_check_initial_delay_ms": 1000, "health_check_period_ms": 1000,
                          "health_check_failure_threshold": 5}
SMALL = RecordConfig(n_points=128, render=False)


# --- the processes this module starts -------------------------------------------------

def _proc_table() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, start time) of every process."""
    table = {}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        table[int(pid)] = (int(fields[1]), fields[19])  # ppid, starttime
    return table


def _descendants(root: int) -> set[tuple[int, str]]:
    """(pid, start time) of every live descendant of `root`."""
    table = _proc_table()
    children: dict[int, list[int]] = {}
    for pid, (ppid, _) in table.items():
        children.setdefault(ppid, []).append(pid)
    found, todo = set(), list(children.get(root, []))
    while todo:
        pid = todo.pop()
        found.add((pid, table[pid][1]))
        todo += children.get(pid, [])
    return found


def _still_running(procs: set[tuple[int, str]]) -> set[tuple[int, str]]:
    table = _proc_table()
    left = set()
    for pid, start in procs:
        if pid in table and table[pid][1] == start:
            try:
                with open(f"/proc/{pid}/stat") as f:
                    if f.read().rsplit(")", 1)[1].split()[0] == "Z":  # a zombie: gone, not reaped yet
                        continue
            except OSError:
                continue
            left.add((pid, start))
    return left


@dataclass
class MultiNode:
    cluster: object            # ray.cluster_utils.Cluster
    started: set = field(default_factory=set)  # (pid, start time) of every process seen under this one

    def note_processes(self) -> None:
        self.started |= _descendants(os.getpid())

    def worker_node_ids(self) -> set[str]:
        return {n.node_id for n in self.cluster.worker_nodes}

    def crash_node(self, node_id: str) -> None:
        """SIGKILL every process of worker node `node_id` (a machine that crashes). Any
        thread may call it (adding a node may not: Ray sets signal handlers then)."""
        [node] = [n for n in self.cluster.worker_nodes if n.node_id == node_id]
        self.note_processes()
        self.cluster.remove_node(node, allow_graceful=False)

    def top_up(self) -> None:
        """Add 1-CPU worker nodes until there are WORKER_NODES again (an autoscaler
        replacing a lost machine)."""
        while len(self.cluster.worker_nodes) < WORKER_NODES:
            self.cluster.add_node(num_cpus=1)
        self.cluster.wait_for_nodes()
        self.note_processes()


@pytest.fixture(scope="module")
def multinode():
    import ray
    from ray.cluster_utils import Cluster
    was_up = ray.is_initialized()  # conftest's private instance: one driver, one Ray
    if was_up:
        ray.shutdown()
    tmp = Path(f"/tmp/rmn-{os.getpid()}")  # short: Ray's socket paths under it must fit in 107 characters
    env = pytest.MonkeyPatch()
    env.setenv("RAY_TMPDIR", str(tmp))
    # the nodes' workers import this checkout (they inherit the environment of the raylets)
    env.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    port = free_port()
    env.setenv("RAY_API_SERVER_ADDRESS", f"http://127.0.0.1:{port}")  # ray_session.state_api_pinned
    env.delenv("RAY_ADDRESS", raising=False)
    mn = MultiNode(cluster=None)
    try:
        mn.cluster = Cluster(initialize_head=True, enable_token_auth=False, head_node_args=dict(
            num_cpus=0, include_dashboard=True, dashboard_host="127.0.0.1", dashboard_port=port,
            dashboard_agent_listen_port=free_port(21000, 22000), _system_config=FAST_FAILURE_DETECTION))
        for _ in range(WORKER_NODES):
            mn.cluster.add_node(num_cpus=1)
        ray.init(address=mn.cluster.address, log_to_driver=False)
        mn.cluster.wait_for_nodes()
        mn.note_processes()
        yield mn
    finally:  # also after a failed start or a failed test: never leave a node behind
        mn.note_processes()
        try:
            ray.shutdown()
        finally:
            try:
                if mn.cluster is not None:
                    mn.cluster.shutdown()
            finally:
                deadline = time.time() + 20
                while _still_running(mn.started) and time.time() < deadline:
                    time.sleep(0.2)
                for pid, _ in _still_running(mn.started):  # our own processes, by pid
                    try:
                        os.kill(pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
                # on a loaded machine a worker can outlive the 20 s; killed, it must go
                deadline = time.time() + 10
                while _still_running(mn.started) and time.time() < deadline:
                    time.sleep(0.2)
                left = _still_running(mn.started)
                env.undo()
                shutil.rmtree(tmp, ignore_errors=True)
                if was_up:  # the next modules' ray_local: a new instance, the State API pinned to it
                    port = free_port()
                    os.environ["RAY_API_SERVER_ADDRESS"] = f"http://127.0.0.1:{port}"  # ray_local restores it
                    start_private_ray(port)
    assert not left, f"processes of the cluster still running after its shutdown and SIGKILL: {sorted(left)}"


@pytest.fixture(autouse=True)
def whole_cluster(multinode):
    """Each test starts on WORKER_NODES worker nodes: a node an earlier test crashed is
    replaced (the nodes left can place every test's workers without it)."""
    multinode.top_up()
    yield multinode


# --- training -------------------------------------------------------------------------

def _diffusion_config(run: Path, max_steps: int, checkpoint_every: int, max_failures: int):
    # 0.5 CPU a worker: the two fit on one 1-CPU node, so only SPREAD puts them on two
    return apply_overrides(diffusion_profile("tiny"), {
        "run": str(run),
        "schedule": {"max_steps": max_steps, "checkpoint_every": checkpoint_every, "log_every": 10, "batch_size": 8},
        "resources": {"num_workers": 2, "cpus_per_worker": 0.5, "max_failures": max_failures,
                      "placement_strategy": "SPREAD"}})


def _workers(stage: Path) -> dict[int, dict]:
    out = {}
    for rank in (0, 1):
        try:
            out[rank] = json.loads((stage / "workers" / f"rank{rank}.json").read_text())
        except (OSError, json.JSONDecodeError):
            pass
    return out


def _events(stage: Path) -> list[dict]:
    return [json.loads(line) for line in (stage / "events.jsonl").read_text().splitlines()]


def _registered_checkpoints(stage: Path) -> list[int]:
    """Steps of the checkpoints Ray Train has registered (see the resume test of
    tests/test_train_stages.py: a folder on disk is not yet one to resume from)."""
    steps = []
    for snap in stage.glob("ray/*/checkpoint_manager_snapshot.json"):
        try:
            steps += [r["metrics"]["step"] for r in json.loads(snap.read_text()).get("checkpoint_results", [])]
        except (OSError, json.JSONDecodeError, KeyError):
            continue
    return sorted(steps)


@pytest.mark.timeout(240)
def test_the_two_training_workers_run_on_different_nodes(multinode, tmp_path):
    run = tmp_path / "run"
    _write_tokens(run)
    metrics = train_diffusion(_diffusion_config(run, max_steps=20, checkpoint_every=20, max_failures=0),
                              log=lambda *a: None)
    stage = run / "diffusion"
    assert metrics["steps"] == 20 and (stage / "model.pt").is_file()
    workers = _workers(stage)
    assert sorted(workers) == [0, 1]
    nodes = {w["node_id"] for w in workers.values()}
    assert len(nodes) == 2 and nodes <= multinode.worker_node_ids()  # never the head: it has no CPU
    for rank, w in workers.items():
        assert w["rank"] == rank and w["host"] == socket.gethostname()
        assert int((stage / "workers" / f"rank{rank}.pid").read_text()) == w["pid"]
    assert [e["event"] for e in _events(stage)] == ["start", "end"]


@pytest.mark.timeout(300)
def test_training_resumes_from_its_checkpoint_when_the_node_of_rank_1_crashes(multinode, tmp_path):
    """Once Ray Train has registered a checkpoint, rank 1's node is SIGKILLed whole; the
    controller sees the worker group fail, waits for the cluster to place a new one (on
    the nodes left and the replacement) and resumes from that checkpoint."""
    run = tmp_path / "run"
    _write_tokens(run)
    stage = run / "diffusion"
    cfg = _diffusion_config(run, max_steps=150, checkpoint_every=25, max_failures=2)
    kills, errors = [], []

    def crash_rank1_node():
        try:
            deadline = time.time() + 240
            while time.time() < deadline and not kills:
                steps, workers = _registered_checkpoints(stage), _workers(stage)
                if steps and 1 in workers:
                    kills.append({"step": steps[-1], **workers[1]})
                    multinode.crash_node(workers[1]["node_id"])
                time.sleep(0.05)
        except Exception as e:  # reported by the test, not lost in the thread
            errors.append(e)

    watcher = threading.Thread(target=crash_rank1_node, daemon=True)
    watcher.start()
    metrics = train_diffusion(cfg, log=lambda *a: None)
    watcher.join(30)
    assert not errors, errors
    assert kills, "the node of rank 1 was not crashed mid-run"
    assert metrics["steps"] == 150 and (stage / "model.pt").is_file()
    events = _events(stage)
    # one resume as a rule; a second one would be a group placed on the crashed node in the
    # seconds before the cluster declared it dead (max_failures=2 allows for it)
    kinds = [e["event"] for e in events]
    assert kinds[0] == "start" and kinds[-1] == "end" and set(kinds[1:-1]) == {"resume"} and len(kinds) <= 4, kinds
    resume = events[1]
    assert resume["step"] >= kills[0]["step"] > 0 and resume["world_size"] == 2
    # the new group: two new processes on two nodes that are up, neither the crashed one
    workers = _workers(stage)
    nodes = {w["node_id"] for w in workers.values()}
    assert len(nodes) == 2 and nodes <= multinode.worker_node_ids() and kills[0]["node_id"] not in nodes
    assert workers[1]["pid"] != kills[0]["pid"]


# --- the prepare job ------------------------------------------------------------------

def _prepare_config(out: Path, executor: str, n: int, shard_size: int) -> PrepareConfig:
    # 1 CPU an actor: one actor a node, so the two actors are on two nodes; the third
    # node's CPU is left for Ray Data's own tasks (and for the actor replacing a lost one)
    return PrepareConfig(source="synth", synth_n=n, shard_size=shard_size, output=str(out), record=SMALL,
                         resources=DataResources(workers=2, cpus_per_worker=1.0, executor=executor))


def _markers(out: Path) -> dict[int, dict]:
    return {int(p.name.split("-")[1].split(".")[0]): json.loads(p.read_text())
            for p in (out / "shards").glob("*.done.json")}


def _every_model_is_a_record(manifest: dict, out: Path, n: int) -> None:
    planned = sorted(i["id"] for i in list_items("synth", None, n, 0))
    assert manifest["counts"]["records"] == n and manifest["counts"]["failed"] == 0, manifest["failures_by_reason"]
    assert sorted(i for s in manifest["shards"] for i in s["ids"]) == planned
    assert sorted(i for m in _markers(out).values() for i in m["ids"]) == planned


@pytest.mark.timeout(240)
def test_the_prepare_job_builds_shards_on_several_nodes(multinode, tmp_path):
    out = tmp_path / "out"
    manifest = prepare(_prepare_config(out, "ray_data", n=12, shard_size=2), log=lambda m: None)
    _every_model_is_a_record(manifest, out, 12)
    markers = _markers(out)
    assert sorted(markers) == list(range(6))
    nodes = {m["node_id"] for m in markers.values()}
    assert len(nodes) >= 2 and nodes <= multinode.worker_node_ids()
    assert {m["host"] for m in markers.values()} == {socket.gethostname()}


@pytest.mark.timeout(300)
@pytest.mark.parametrize("executor", ["ray_data", "actors"])
def test_a_node_that_crashes_mid_prepare_costs_no_model(multinode, tmp_path, executor):
    """As soon as a shard is finished, the node that built it is SIGKILLed whole: its
    actor is busy with (or queued) its next shards. Those are built again on the nodes
    left, in the same run: every planned model is a record, without a rerun."""
    out = tmp_path / "out"
    n = 24
    cfg = _prepare_config(out, executor, n=n, shard_size=3)
    lines, result, errors = [], {}, []

    def job():
        try:
            result["manifest"] = prepare(cfg, log=lines.append)
        except BaseException as e:
            errors.append(e)

    thread = threading.Thread(target=job, daemon=True)
    thread.start()
    deadline = time.time() + 120
    victim = None
    while victim is None and time.time() < deadline and thread.is_alive():
        markers = _markers(out) if (out / "shards").is_dir() else {}
        if markers:
            victim = next(iter(markers.values()))["node_id"]
        time.sleep(0.02)
    assert victim, f"no shard was finished: {lines}"
    done_before = set(_markers(out))
    multinode.crash_node(victim)
    thread.join(240)
    assert not thread.is_alive(), f"the job did not finish: {lines}"
    assert not errors, errors
    assert len(done_before) < n // 3, "the job was over before the node crashed"  # 8 shards
    _every_model_is_a_record(result["manifest"], out, n)
    # the crashed node's shards really went: built again elsewhere, said so in the log
    rebuilt = "building it again" if executor == "actors" else "one more pass"
    assert any(rebuilt in line for line in lines), lines
    assert not any("left for a rerun" in line for line in lines), lines
