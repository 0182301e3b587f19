"""Many edits in one go: ``cm-mitsuba batch SPECS... --out DIR``, on Ray when it is installed.

Each spec runs in a process of its own, so a case that raises, segfaults or runs past its
time limit is recorded as failed and the batch goes on. With Ray (``pip install
cm_mitsuba[cluster]``) each case is one Ray task: a local Ray instance by default, or the
cluster at ``address``; without Ray the cases run one after another in worker
subprocesses. A case's folder is ``DIR/<spec name>/``: the run's files, then ``case.json``
(status, message, wall-clock, peak memory and, with ``metrics``, the fidelity figures read
back from its files) and ``fidelity_row.png``. Re-running skips the cases whose
``case.json`` says ``ok`` or ``rejected`` (finished: the output, or the Boolean fallback, is
there); failed, crashed and timed-out cases run again. The batch ends with ``summary.json``
and ``index.html`` (see :mod:`cm_mitsuba.fidelity.report`).

==========  =============================================================================
status      meaning
==========  =============================================================================
ok          the edit finished and its output passed every check
rejected    it finished with the plain Boolean as output (the blend was invalid: exit 1)
failed      it stopped with an error (bad input, a failed stage): ``message`` says which
crashed     its process died (a native crash, out of memory): ``message`` names the signal
timeout     it ran past ``timeout`` seconds and was stopped
==========  =============================================================================
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from ..io.files import write_json

DONE = ("ok", "rejected")


@dataclass(frozen=True)
class BatchConfig:
    """Settings of :func:`run_batch`.

    ===============  ===================================================================
    fast             reduced iterations and resolutions (previews, tests)
    metrics          measure each finished case from its files (fidelity suite) and draw
                     its contact-sheet row
    timeout          seconds a case may run before it is stopped
    ray              ``None``: Ray if it is installed; ``True``: Ray or an error;
                     ``False``: worker subprocesses
    address          Ray cluster to join (``None``: start a local instance)
    cpus_per_task    cores each case asks for (and Dr.Jit's thread count in it)
    scorers          optional image-quality scorers (``NAME=WEIGHTS``; see fidelity.scorers)
    progress         a progress bar over the cases (quiet when not on a terminal)
    ===============  ===================================================================
    """

    fast: bool = False
    metrics: bool = True
    timeout: float = 3600.0
    ray: bool | None = None
    address: str | None = None
    cpus_per_task: int = max(1, min(os.cpu_count() or 1, 4))
    scorers: tuple[str, ...] = ()
    progress: bool = True

    def __post_init__(self):
        if not self.timeout > 0 or self.cpus_per_task < 1:
            raise ValueError("BatchConfig: need timeout > 0 and cpus_per_task >= 1")


def case_name(spec: Path) -> str:
    return Path(spec).stem


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, in MB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ----------------------------------------------------------------------------------------
# One case (runs in its own process)
# ----------------------------------------------------------------------------------------

def run_case(spec_path: str, folder: str, fast: bool = False, metrics: bool = True,
             scorers: tuple[str, ...] = ()) -> dict:
    """Run one edit spec into ``folder``, measure it from its files, write ``case.json``."""
    from ..errors import BadInput, InvalidResult
    from ..io.files import load_object
    from .run import run_edit
    from ..spec import load_spec

    start = time.perf_counter()
    folder_path = Path(folder)
    record = {"name": case_name(Path(spec_path)), "spec": str(spec_path), "folder": str(folder_path.resolve())}
    try:
        spec = load_spec(spec_path)
        record["prompt"] = spec.prompt
        try:
            result = run_edit(spec, folder_path, progress=False, fast=fast)
            record.update(status="ok", message="")
            report = result.report
        except InvalidResult as exc:
            record.update(status="rejected", message=str(exc))
            report = json.loads((folder_path / "report.json").read_text())
        record["stages"] = {k: v.get("seconds") for k, v in report.get("stages", {}).items()}
        if metrics:
            from ..fidelity.metrics import FAST_CLOSEUPS, case_metrics
            from ..fidelity.report import contact_row
            from ..fidelity.scorers import load_scorers

            loaded, skipped = load_scorers(list(scorers))
            figures, renders = case_metrics(folder_path, load_object(spec.mesh), scorers=loaded,
                                            **(FAST_CLOSEUPS if fast else {}))
            figures["quality"]["skipped"] = skipped
            record["metrics"] = figures
            record["row"] = str(contact_row(folder_path, renders))
    except BadInput as exc:
        record.update(status="failed", message=f"bad input: {exc}")
    except Exception as exc:  # a failed stage: recorded, the batch goes on
        record.update(status="failed", message=f"{type(exc).__name__}: {exc}")
    record["seconds_total"] = round(time.perf_counter() - start, 2)
    record["peak_rss_mb"] = round(peak_rss_mb(), 1)
    write_json(folder_path / "case.json", record)
    return record


def _worker_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m cm_mitsuba.pipeline.batch", description="run one batch case (internal)")
    p.add_argument("spec")
    p.add_argument("folder")
    p.add_argument("--fast", action="store_true")
    p.add_argument("--no-metrics", action="store_true")
    p.add_argument("--scorer", action="append", default=[])
    args = p.parse_args(argv)
    record = run_case(args.spec, args.folder, args.fast, not args.no_metrics, tuple(args.scorer))
    return 0 if record["status"] in DONE else 1


# ----------------------------------------------------------------------------------------
# The batch
# ----------------------------------------------------------------------------------------

def _failed(name: str, spec: Path, folder: Path, status: str, message: str, seconds: float) -> dict:
    record = {"name": name, "spec": str(spec), "folder": str(folder.resolve()), "status": status,
              "message": message, "seconds_total": round(seconds, 2)}
    write_json(folder / "case.json", record)
    return record


def _subprocess_case(spec: Path, folder: Path, cfg: BatchConfig) -> dict:
    """One case in a worker subprocess of its own process group (so a timeout ends all of it)."""
    cmd = [sys.executable, "-m", "cm_mitsuba.pipeline.batch", str(spec), str(folder)]
    cmd += ["--fast"] if cfg.fast else []
    cmd += [] if cfg.metrics else ["--no-metrics"]
    for s in cfg.scorers:
        cmd += ["--scorer", s]
    env = dict(os.environ, CM_MITSUBA_THREADS=str(cfg.cpus_per_task))
    folder.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with open(folder / "worker.log", "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        try:
            code = proc.wait(timeout=cfg.timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return _failed(case_name(spec), spec, folder, "timeout", f"stopped after {cfg.timeout:g} s",
                           time.perf_counter() - start)
        except BaseException:      # Ctrl-C: take the worker down with us
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            raise
    record_path = folder / "case.json"
    if code < 0 or not record_path.is_file():
        why = f"signal {signal.Signals(-code).name}" if code < 0 else f"exit {code} without a record"
        return _failed(case_name(spec), spec, folder, "crashed", f"the worker process died ({why}); see "
                       "worker.log", time.perf_counter() - start)
    return json.loads(record_path.read_text())


def _ray_cases(todo: list[tuple[Path, Path]], cfg: BatchConfig, bar) -> list[dict]:
    """Every case as one Ray task (a local instance unless ``cfg.address``).

    Only as many tasks as the cluster can run at once are in flight, so a task's time since
    submission is its running time and ``cfg.timeout`` applies to each case, not to its wait.
    """
    import ray

    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=cfg.address, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {"CM_MITSUBA_THREADS": str(cfg.cpus_per_task)}})
    task = ray.remote(num_cpus=cfg.cpus_per_task, max_retries=0)(run_case)
    slots = max(1, int(ray.cluster_resources().get("CPU", 1) // cfg.cpus_per_task))
    queue = list(todo)
    pending: dict = {}
    records = []

    def finish(spec, folder, record):
        records.append(record)
        if bar is not None:
            bar.update(1)

    try:
        while queue or pending:
            while queue and len(pending) < slots:
                spec, folder = queue.pop(0)
                ref = task.remote(str(spec), str(folder), cfg.fast, cfg.metrics, cfg.scorers)
                pending[ref] = (spec, folder, time.time())
            done, _ = ray.wait(list(pending), num_returns=1, timeout=5.0)
            now = time.time()
            for ref in done:
                spec, folder, t0 = pending.pop(ref)
                try:
                    finish(spec, folder, ray.get(ref))
                except (ray.exceptions.WorkerCrashedError, ray.exceptions.RayTaskError,
                        ray.exceptions.TaskCancelledError) as exc:
                    status = "crashed" if isinstance(exc, ray.exceptions.WorkerCrashedError) else "failed"
                    finish(spec, folder, _failed(case_name(spec), spec, folder, status,
                                                 f"Ray: {str(exc).strip().splitlines()[0][:300]}", now - t0))
            for ref, (spec, folder, t0) in list(pending.items()):
                if now - t0 > cfg.timeout:
                    ray.cancel(ref, force=True)
                    pending.pop(ref)
                    finish(spec, folder, _failed(case_name(spec), spec, folder, "timeout",
                                                 f"stopped after {cfg.timeout:g} s", now - t0))
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if started_here:
            ray.shutdown()
    return records


def ray_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("ray") is not None


def run_batch(specs: list[str | os.PathLike], out: str | os.PathLike, config: BatchConfig | None = None,
              summary_extra: dict | None = None) -> dict:
    """Run every spec into ``out/<spec name>/`` and write the summary; returns ``summary.json``'s data."""
    from ..errors import BadInput
    from ..fidelity.report import load_records, write_summary

    cfg = config or BatchConfig()
    out = Path(out)
    specs = [Path(s) for s in specs]
    missing = [str(s) for s in specs if not s.is_file()]
    if missing:
        raise BadInput(f"edit spec(s) not found: {', '.join(missing)}")
    names = [case_name(s) for s in specs]
    if len(set(names)) != len(names):
        raise BadInput("two specs share a file name; a case's folder is named after its spec: rename one")
    use_ray = ray_available() if cfg.ray is None else cfg.ray
    if use_ray and not ray_available():
        raise BadInput("Ray is not installed: pip install cm_mitsuba[cluster] (or run without --ray)")
    out.mkdir(parents=True, exist_ok=True)
    todo = []
    for spec in specs:
        record = out / case_name(spec) / "case.json"
        if record.is_file() and json.loads(record.read_text()).get("status") in DONE:
            continue
        todo.append((spec, out / case_name(spec)))
    bar = None
    if cfg.progress and todo:
        from tqdm.auto import tqdm
        bar = tqdm(total=len(todo), desc="batch", unit="case", disable=None)
    start = time.perf_counter()
    try:
        if use_ray:
            _ray_cases(todo, cfg, bar)
        else:
            for spec, folder in todo:
                _subprocess_case(spec, folder, cfg)
                bar.update(1) if bar is not None else None
    finally:
        if bar is not None:
            bar.close()
    records = [r for r in load_records(out) if r["name"] in set(names)]
    extra = {"runner": "ray" if use_ray else "subprocess", "ran": len(todo), "skipped": len(specs) - len(todo),
             "seconds": round(time.perf_counter() - start, 1), "config": asdict(cfg), **(summary_extra or {})}
    summary_path, _ = write_summary(out, records, extra)
    return json.loads(summary_path.read_text())


if __name__ == "__main__":
    # Run the importable module's copy (not this __main__ one), so there is one run_case.
    from cm_mitsuba.pipeline.batch import _worker_main as worker_main

    sys.exit(worker_main(sys.argv[1:]))
