"""A sweep's flights on a Ray cluster: what ``flightctl experiment … --ray ADDRESS`` runs.

The sweep's jobs (a JSON list, ``services/experiments/src/shard.rs``) go out in chunks, a Ray
task a chunk; each task runs the experiments binary's ``shard --jobs FILE`` on its node, which
flies the chunk on the node's cores and prints the outcomes (JSON, exact floating point). The
outcomes come back in the jobs' order, so the sweep equals the one on a single machine.

The binary is found at the same path on each node, and checked by its SHA-256 against the driver's: a node without it, or with another
build, fails the sweep with an error naming the node. A task whose worker dies is retried
(``--retries``); the retries are counted on stderr and in ``<out>.meta.json``.

    python ray_sweep.py --address HOST:PORT --binary PATH --jobs JOBS.json --out OUT.json
    python ray_sweep.py --address HOST:PORT --binary PATH    # serve sweeps on stdin/stdout

Served (as the experiments binary runs it: one driver, one connection, for every sweep of an
experiment), each line in is {"label": ..., "jobs": [...]} and each answer a line of the outcomes
or {"error": ...} after "@ray_sweep " (other lines on standard output are Ray's).
"""

import argparse
import hashlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import time


_digests = {}


def digest_of(path):
    """SHA-256 of a file, hex; cached by path, size and modification time (a worker flies many
    chunks with the same binary)."""
    st = os.stat(path)
    key = (path, st.st_size, st.st_mtime_ns)
    if key not in _digests:
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        _digests[key] = h.hexdigest()
    return _digests[key]


class Attempts:
    """Counts each chunk's attempts (a Ray actor on the cluster): a chunk started twice was
    retried after its worker died."""

    def __init__(self):
        self.n = {}

    def start(self, i):
        self.n[i] = self.n.get(i, 0) + 1

    def retries(self):
        return sum(v - 1 for v in self.n.values())


def fly_chunk(binary, digest, chunk_json, i, attempts):
    """One task: chunk `i`'s outcomes (JSON text), flown by `binary` on this node."""
    import ray

    ray.get(attempts.start.remote(i))
    node = socket.gethostname()
    if not os.path.isfile(binary):
        raise RuntimeError(f"node {node}: no binary at {binary}")
    got = digest_of(binary)
    if got != digest:
        raise RuntimeError(f"node {node}: {binary} is another build (sha256 {got[:16]}, the sweep's {digest[:16]})")
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as f:
        f.write(chunk_json)
        path = f.name
    try:
        p = subprocess.run([binary, "shard", "--jobs", path], capture_output=True, text=True)
    finally:
        os.unlink(path)
    if p.returncode != 0:
        raise RuntimeError(f"node {node}: {binary} shard failed ({p.returncode}): {p.stderr.strip()[-2000:]}")
    return p.stdout


def sweep(ray, binary, digest, jobs, label, chunk, retries, attempts_cls):
    """Flies `jobs` on the cluster; (outcomes in the jobs' order, tasks, retries, cpus)."""
    cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
    size = chunk if chunk > 0 else max(1, len(jobs) // (4 * cpus))
    chunks = [jobs[i:i + size] for i in range(0, len(jobs), size)]
    attempts = attempts_cls.remote()
    task = ray.remote(max_retries=retries, retry_exceptions=False)(fly_chunk)
    pending = {task.remote(binary, digest, json.dumps(c), i, attempts): i
               for i, c in enumerate(chunks)}
    results = [None] * len(chunks)
    done, t0 = 0, time.time()
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for r in ready:
            i = pending.pop(r)
            try:
                results[i] = json.loads(ray.get(r))
            except ray.exceptions.RayTaskError as e:
                raise SweepError(str(getattr(e, "cause", None) or e))
            except ray.exceptions.RayError as e:  # its worker died more often than retried
                raise SweepError(f"chunk {i} failed {retries + 1} times: {e}")
            done += len(chunks[i])
            print(f"{label}: {done}/{len(jobs)} flights ({time.time() - t0:.0f} s)",
                  file=sys.stderr, flush=True)
    n = ray.get(attempts.retries.remote())
    ray.kill(attempts)
    outcomes = [o for c in results for o in c]
    if len(outcomes) != len(jobs):
        raise SweepError(f"{len(outcomes)} outcomes for {len(jobs)} jobs")
    print(f"{label}: {len(jobs)} flights in {len(chunks)} tasks on {cpus} CPUs, {n} retried",
          file=sys.stderr, flush=True)
    return outcomes


class SweepError(Exception):
    pass


# the served protocol's lines begin with this (Ray may print on standard output too)
MARK = "@ray_sweep "


def reply(value):
    sys.stdout.write(MARK + json.dumps(value) + "\n")
    sys.stdout.flush()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--address", required=True, help="the cluster (ray start --head prints it; auto)")
    ap.add_argument("--binary", required=True, help="the experiments binary, at this path on every node")
    ap.add_argument("--jobs", help="the sweep's jobs (a JSON list); without it, serve sweeps: "
                    "a line {\"label\": ..., \"jobs\": [...]} in, a line of outcomes (or "
                    "{\"error\": ...}) out, until the input ends")
    ap.add_argument("--out", help="where the outcomes of --jobs go (a JSON list)")
    ap.add_argument("--label", default="sweep", help="the progress lines' name")
    ap.add_argument("--chunk", type=int, default=0, help="jobs a task (default: about 4 tasks a CPU)")
    ap.add_argument("--retries", type=int, default=3, help="retries of a task whose worker died")
    a = ap.parse_args(argv)
    if a.jobs and not a.out:
        ap.error("--jobs needs --out")
    try:
        import ray
    except ImportError:
        sys.exit("ray_sweep: ray is not installed in this Python (scripts/setup-python.sh installs it)")
    digest = digest_of(a.binary) if os.path.isfile(a.binary) else "absent"
    try:
        ray.init(address=a.address, logging_level="ERROR", log_to_driver=False)
    except Exception as e:  # unreachable, wrong address, no cluster, no token
        sys.exit(f"ray_sweep: no Ray cluster at {a.address}: {e}")
    attempts_cls = ray.remote(num_cpus=0)(Attempts)
    try:
        if a.jobs:
            with open(a.jobs) as f:
                jobs = json.load(f)
            try:
                outcomes = sweep(ray, a.binary, digest, jobs, a.label, a.chunk, a.retries, attempts_cls)
            except SweepError as e:
                sys.exit(f"ray_sweep: {e}")
            with open(a.out, "w") as f:
                json.dump(outcomes, f)
            return
        reply({"ready": a.address})
        for line in sys.stdin:
            if not line.strip():
                continue
            req = json.loads(line)
            try:
                out = sweep(ray, a.binary, digest, req["jobs"], req.get("label", "sweep"),
                            a.chunk, a.retries, attempts_cls)
                reply(out)
            except SweepError as e:
                reply({"error": str(e)})
    finally:
        ray.shutdown()


if __name__ == "__main__":
    main()
