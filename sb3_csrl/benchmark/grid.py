"""Running a grid of benchmark runs: local worker processes or Ray, resumable, fault tolerant.

Each finished run is written at once to ``out/runs/<key>-<digest>.json`` (atomically), so an
interrupted sweep keeps everything finished and skips it when restarted. The digest
(:attr:`RunSpec.digest`) hashes every setting that changes the result, so a run under other
settings (``--episodes 40`` after 25) is run again and stored beside the old one, which a
sweep with the old settings still finds: like rl-zoo, which writes every training to a new
``logs/<algo>/<env>_<n>`` folder with its config rather than reuse or refuse, the command does
what its flags say and never overwrites a result. A run that raises, or whose worker process
dies (killed, out of memory), is written as ``out/errors/<key>.txt`` and the others go on.
Results do not depend on the backend: every run seeds its algorithm and its env from its own seed.
"""

from __future__ import annotations

import json
import os
import signal
import tempfile
import traceback
from collections.abc import Iterable
from typing import Any

from sb3_csrl.benchmark.runs import RunSpec, execute


def result_path(out: str, spec: RunSpec) -> str:
    return os.path.join(out, "runs", f"{spec.key}-{spec.digest}.json")


def error_path(out: str, spec: RunSpec) -> str:
    return os.path.join(out, "errors", spec.key + ".txt")


def started_path(out: str, spec: RunSpec) -> str:
    """The note of the process running ``spec`` (its pid), there while the run is in progress."""
    return os.path.join(out, "running", spec.key + ".pid")


def _write(path: str, text: str) -> None:
    """Write ``text`` to ``path`` atomically (a crash leaves no half-written file)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _remove(path: str) -> None:
    if os.path.exists(path):
        os.remove(path)


def run_and_store(spec: RunSpec, out: str) -> tuple[str, str | None]:
    """Run ``spec`` and store its result (or its traceback); returns (key, error or None).
    Runs in a worker: nothing but the key and the error travels back."""
    try:
        record = execute(spec, out)
    except Exception:  # a failing run is reported, the sweep goes on
        message = traceback.format_exc()
        _write(error_path(out, spec), message)
        return spec.key, message
    _write(result_path(out, spec), json.dumps(record))
    _remove(error_path(out, spec))
    return spec.key, None


def _run_in_pool(spec: RunSpec, out: str) -> tuple[str, str | None]:
    """:func:`run_and_store` in a pool's worker, its pid noted under ``out/running/`` while the
    run is in progress (so that a worker that dies is told by its run)."""
    _write(started_path(out, spec), str(os.getpid()))
    try:
        return run_and_store(spec, out)
    finally:
        _remove(started_path(out, spec))


def pending(specs: Iterable[RunSpec], out: str) -> list[RunSpec]:
    """The runs of ``specs`` without a stored result (a restart skips the others)."""
    return [spec for spec in specs if not os.path.exists(result_path(out, spec))]


def run_grid(
    specs: list[RunSpec], out: str, workers: int = 1, ray_address: str | None = None, progress: bool = True, fresh: bool = False,
) -> dict[str, str]:
    """Run every pending spec; returns the errors by run key. With ``ray_address`` the runs go
    to a Ray cluster (``"auto"``, an address, or ``"local"`` for a local instance), else to
    ``workers`` local processes; ``fresh`` gives each run a process of its own (so that its
    peak memory is its own)."""
    todo = pending(specs, out)
    errors: dict[str, str] = {}
    if not todo:
        return errors
    bar = _progress(len(todo), len(specs) - len(todo)) if progress else None
    if ray_address is not None:
        results = _run_on_ray(todo, out, ray_address)
    elif workers <= 1 and not fresh:
        results = (run_and_store(spec, out) for spec in todo)
    else:
        results = _run_on_processes(todo, out, max(1, workers), fresh)
    for key, error in results:
        if error is not None:
            errors[key] = error
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"{len(errors)} failed" if errors else key)
    if bar is not None:
        bar.close()
    return errors


def _progress(total: int, done: int) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=f"runs ({done} already done)" if done else "runs", unit="run")


def _run_on_processes(specs: list[RunSpec], out: str, workers: int, fresh: bool):
    """Run ``specs`` on a pool of ``workers`` processes. A worker that dies (``kill -9``, the
    out-of-memory killer, a crash in native code) breaks the whole pool: its run is reported as
    an error, the runs the pool stopped with it (by SIGTERM) are run again in a new pool. A
    worker killed by SIGTERM looks like those: its run is run again too, or, when no run of
    that pool finished, every run it stopped is reported."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    options: dict[str, Any] = {"mp_context": multiprocessing.get_context("spawn"), "max_tasks_per_child": 1} if fresh else {}
    while specs:
        for spec in specs:
            _remove(started_path(out, spec))  # a note left by an interrupted sweep is no run of this pool
        broken, finished = [], 0
        with ProcessPoolExecutor(max_workers=workers, **options) as pool:
            processes = getattr(pool, "_processes", {})  # pid -> Process (CPython's): the dead worker's exit code
            futures = {pool.submit(_run_in_pool, spec, out): spec for spec in specs}
            for future in as_completed(futures):
                try:
                    result = future.result()
                except BrokenProcessPool:
                    broken.append(futures[future])
                    continue
                finished += 1
                yield result
        # the pool has stopped and joined its workers: their exit codes are known
        specs, stopped = [], []
        for spec in broken:
            if os.path.exists(result_path(out, spec)):  # it finished, but its answer was lost with the pool
                finished += 1
                yield spec.key, None
                continue
            pid = _started_pid(out, spec)
            if pid is None:
                specs.append(spec)  # never started: run it in the new pool
                continue
            code = processes[pid].exitcode if pid in processes else None
            if code is None or code == -signal.SIGTERM:  # how the broken pool stops the workers it still has
                stopped.append((spec, pid, code))
            else:
                finished += 1
                yield spec.key, _died(out, spec, pid, code)
        if finished:
            specs += [spec for spec, _, _ in stopped]
        else:  # nothing told apart (a worker killed by SIGTERM looks like one the pool stopped): report, not loop
            blamed, specs = (stopped, specs) if stopped else ([(spec, None, None) for spec in specs], [])
            for spec, pid, code in blamed:
                yield spec.key, _died(out, spec, pid, code, alone=False)
    for folder, _, _ in sorted(os.walk(os.path.join(out, "running")), reverse=True):  # the notes' folders, now empty
        if not os.listdir(folder):
            os.rmdir(folder)


def _started_pid(out: str, spec: RunSpec) -> int | None:
    try:
        with open(started_path(out, spec)) as f:
            return int(f.read())
    except (OSError, ValueError):
        return None


def _died(out: str, spec: RunSpec, pid: int | None, code: int | None, alone: bool = True) -> str:
    """Report ``spec`` as a run whose worker process died (its exit code or signal, if known)."""
    if code is None:
        how = "its exit code is unknown"
    elif code < 0:
        name = signal.Signals(-code).name if -code in signal.valid_signals() else "an unknown signal"
        how = f"killed by signal {-code} ({name}{', as the out-of-memory killer does' if -code == signal.SIGKILL else ''})"
    else:
        how = f"exit code {code}"
    worker = "a worker process" if pid is None else f"the worker process (pid {pid})"
    whose = "running this run" if alone else "running this run or one beside it (the broken pool stopped them all)"
    message = (f"{worker} {whose} died before the run finished: {how}. "
               f"The other runs went on in a new pool; run the command again to retry this one.\n")
    _write(error_path(out, spec), message)
    _remove(started_path(out, spec))
    return message


def _run_on_ray(specs: list[RunSpec], out: str, address: str):
    try:
        import ray
    except ImportError:
        raise SystemExit("--ray-address needs Ray: pip install 'sb3-csrl[ray]'") from None
    started = not ray.is_initialized()
    if started:
        ray.init(address=None if address == "local" else address, include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(max_calls=1)(run_and_store)  # a fresh worker per run
        running = {remote.remote(spec, os.path.abspath(out)): spec for spec in specs}
        while running:
            done, _ = ray.wait(list(running), num_returns=1)
            spec = running.pop(done[0])
            try:
                result = ray.get(done[0])
            except ray.exceptions.RayError as error:  # its worker died (Ray retried the run first)
                result = spec.key, f"the Ray worker running this run died before the run finished: {error}\n"
                _write(error_path(out, spec), result[1])
            yield result
    finally:
        if started and address == "local":
            ray.shutdown()


def load_results(out: str, specs: Iterable[RunSpec]) -> list[dict[str, Any]]:
    """The stored results of ``specs`` (those that finished)."""
    results = []
    for spec in specs:
        path = result_path(out, spec)
        if os.path.exists(path):
            with open(path) as f:
                results.append(json.load(f))
    return results
