"""What one study's storage costs per trial, and how many processes it serves.

Each process runs trials of an objective that trains nothing: it sleeps ``--sleep`` seconds
(1 s), with Optuna's ``RandomSampler`` so that no sampler's time is billed to the storage.
Around the sleep, every trial does what a real one does to the storage: ask, two suggested
parameters, three user attributes, the upload of a 1 MB file to a file-system artifact store,
and tell. The storage's milliseconds per trial are the trial's time less the sleep.

    python benchmarks/storage_overhead.py [--processes 1 2 4 8 16] [--sleep 1.0]
        [--trials 10] [--storages sqlite postgresql journal-redis grpc-postgresql]

- ``sqlite``: the package's storage (WAL, busy timeout, heartbeat) on a file;
- ``postgresql``: the same on ``postgresql://postgres@127.0.0.1:5432/test``;
- ``journal-redis``: Optuna's ``JournalStorage`` on ``JournalRedisBackend``, with a
  ``redis-server`` started here (skipped where there is none);
- ``grpc-postgresql``: Optuna's ``GrpcStorageProxy`` in front of the PostgreSQL storage, one
  proxy server process for all clients.

Writes ``storage-overhead.csv`` (one row per storage and process count: trials per second,
the ratio to linear, the storage's median and p99 ms per trial) and ``storage-overhead.png``.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import shutil
import socket
import subprocess
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
import pandas as pd
from provenance import write_versions  # benchmarks/, the script's own folder

ROOT = Path(__file__).resolve().parents[1]
POSTGRES = "postgresql://postgres@127.0.0.1:5432/test"
REDIS_PORT = 6391
GRPC_PORT = 13001


def connect(kind: str, url: str):
    import optuna

    from hpo_nowcast.study.storage import open_storage

    if kind in ("sqlite", "postgresql"):
        return open_storage(url)
    if kind == "journal-redis":
        from optuna.storages.journal import JournalRedisBackend

        return optuna.storages.JournalStorage(JournalRedisBackend(url))
    return optuna.storages.GrpcStorageProxy(host="127.0.0.1", port=GRPC_PORT)


def worker(kind: str, url: str, study: str, trials: int, sleep: float, store: str, start, out):
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    payload = Path(store) / f"payload-{os.getpid()}.bin"
    payload.write_bytes(os.urandom(1 << 20))
    artifacts = optuna.artifacts.FileSystemArtifactStore(store)
    handle = optuna.load_study(
        study_name=study,
        storage=connect(kind, url),
        sampler=optuna.samplers.RandomSampler(seed=os.getpid()),
    )
    start.wait()
    costs = []  # per trial: ms of ask (with the two parameters), attributes, upload, tell
    for _ in range(trials):
        clock = [time.perf_counter()]
        trial = handle.ask()
        x = trial.suggest_float("x", 0.0, 1.0)
        trial.suggest_int("units", 20, 200, log=True)
        clock.append(time.perf_counter())
        time.sleep(sleep)
        clock.append(time.perf_counter())
        for key in ("epochs", "train_seconds", "cpu_seconds"):
            trial.set_user_attr(key, 1.0)
        clock.append(time.perf_counter())
        optuna.artifacts.upload_artifact(
            artifact_store=artifacts, file_path=str(payload), study_or_trial=trial
        )
        clock.append(time.perf_counter())
        handle.tell(trial, x)
        clock.append(time.perf_counter())
        ms = np.diff(clock) * 1000
        costs.append((ms[0], ms[2], ms[3], ms[4]))
    out.put(costs)


def measure(kind: str, url: str, processes: int, trials: int, sleep: float) -> dict:
    import optuna

    name = f"overhead-{uuid.uuid4().hex[:8]}"
    optuna.create_study(study_name=name, storage=connect(kind, url))
    context = multiprocessing.get_context("spawn")
    start, out = context.Barrier(processes + 1), context.Queue()
    with tempfile.TemporaryDirectory() as store:
        workers = [
            context.Process(target=worker, args=(kind, url, name, trials, sleep, store, start, out))
            for _ in range(processes)
        ]
        for process in workers:
            process.start()
        start.wait()  # every process has imported and connected
        began = time.perf_counter()
        costs = [c for _ in workers for c in out.get(timeout=600)]
        wall = time.perf_counter() - began
        for process in workers:
            process.join()
    parts = np.array(costs)
    total = parts.sum(axis=1)
    return {
        "storage": kind,
        "processes": processes,
        "trials": len(costs),
        "sleep_s": sleep,
        "wall_s": round(wall, 2),
        "trials_per_s": len(costs) / wall,
        "storage_ms_median": float(np.median(total)),
        "storage_ms_p99": float(np.percentile(total, 99)),
        **{
            f"{name}_ms_median": float(np.median(parts[:, i]))
            for i, name in enumerate(("ask", "attributes", "upload", "tell"))
        },
    }


def start_redis(folder: Path) -> subprocess.Popen | None:
    binary = shutil.which("redis-server")
    if binary is None:
        return None
    server = subprocess.Popen(
        [binary, "--port", str(REDIS_PORT), "--save", "", "--appendonly", "no"],
        cwd=folder,
        stdout=subprocess.DEVNULL,
    )
    for _ in range(50):
        with socket.socket() as probe:
            if probe.connect_ex(("127.0.0.1", REDIS_PORT)) == 0:
                return server
        time.sleep(0.1)
    server.kill()
    return None


def serve_grpc(url: str) -> None:
    import optuna

    from hpo_nowcast.study.storage import open_storage

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    optuna.storages.run_grpc_proxy_server(open_storage(url), host="127.0.0.1", port=GRPC_PORT)


def plot(table: pd.DataFrame, path: Path) -> None:
    from hpo_nowcast.evaluation.figures import pyplot, save_figure

    plt = pyplot()
    figure, axis = plt.subplots(figsize=(6.5, 4.5))
    for kind, group in table.groupby("storage", sort=False):
        axis.plot(group["processes"], group["trials_per_s"], marker="o", label=kind)
    one = table[table["processes"] == 1]["trials_per_s"].max()
    counts = sorted(table["processes"].unique())
    axis.plot(counts, [one * c for c in counts], color="gray", linestyle=":", label="linear")
    axis.set_xscale("log", base=2)
    axis.set_yscale("log", base=2)
    axis.set_xlabel("processes")
    axis.set_ylabel(f"trials per second ({table['sleep_s'].iloc[0]:g} s objective)")
    axis.grid(True, which="both", alpha=0.3)
    axis.legend(fontsize=8)
    save_figure(plt, figure, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--processes", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    parser.add_argument("--sleep", type=float, default=1.0)
    parser.add_argument("--trials", type=int, default=10, help="per process")
    parser.add_argument(
        "--storages",
        nargs="+",
        default=["sqlite", "postgresql", "journal-redis", "grpc-postgresql"],
    )
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        redis = start_redis(Path(folder)) if "journal-redis" in args.storages else None
        for kind in args.storages:
            if kind == "journal-redis" and redis is None:
                print("journal-redis: no redis-server here, skipped")
                continue
            url = {
                "sqlite": f"sqlite:///{folder}/studies.db",
                "postgresql": POSTGRES,
                "journal-redis": f"redis://127.0.0.1:{REDIS_PORT}",
                "grpc-postgresql": POSTGRES,
            }[kind]
            proxy = None
            if kind == "grpc-postgresql":
                proxy = multiprocessing.get_context("spawn").Process(target=serve_grpc, args=(url,))
                proxy.start()
                time.sleep(3)
            try:
                for processes in args.processes:
                    row = measure(kind, url, processes, args.trials, args.sleep)
                    rows.append(row)
                    print(row, flush=True)
            finally:
                if proxy is not None:
                    proxy.terminate()
                    proxy.join()
        if redis is not None:
            redis.terminate()
    table = pd.DataFrame(rows)
    one = table[table["processes"] == 1].set_index("storage")["trials_per_s"]
    table["of_linear"] = table["trials_per_s"] / (table["storage"].map(one) * table["processes"])
    table.to_csv(args.out / "storage-overhead.csv", index=False, float_format="%.4g")
    write_versions(args.out / "storage-overhead.csv")
    plot(table, args.out / "storage-overhead.png")
    print(table.to_string(index=False))


if __name__ == "__main__":
    main()
