"""Where per-trial work runs: worker processes of this machine, or tasks on a Ray cluster
(docs/generator.md §10).

`mmcd-data generate` (one task per trial) and `ingest` stage 1 (one task per source) hand their
work here. The engine changes where a trial is computed, never what: a task is a pure function of
its item, so the files are byte-identical whichever engine and worker count ran it.

- `local` (the default): `workers` processes of this machine (`concurrent.futures`), or the
  calling process itself for one worker; at most two tasks per worker in flight.
- `ray`: one Ray task per item. Without an address a Ray instance of `workers` CPUs is started
  for the run and stopped after it; `auto` or `ray://HOST:PORT` joins a running cluster (every
  node needs mmcd installed, and the output folder at the same path: a shared file system).
  Ray is imported only here and only for this engine (`pip install -e .[ray]`).

A task that fails does not stop the others: each result comes back as a `Done` holding either
the value or the exception, and the caller decides (generate reports every failed trial id once
the others have landed; ingest raises, as a bug in stage 1 should). Leaving the iteration early
(an error, Ctrl-C) cancels what has not started and waits for what has, so nothing writes after
the caller's clean-up.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Iterable, Iterator
from concurrent import futures
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from typing import Any

from mmcd_data.errors import UserError

ENGINES = ("local", "ray")
# Ray reruns a task whose worker process died (killed, out of memory) this many times before it
# reports the trial as failed; a task that raises is not rerun (the same input fails the same way).
RAY_RETRIES_ON_CRASH = 1


@dataclass
class Done:
    """One item's outcome: its position in the input, and its value or the exception it raised."""

    index: int
    value: Any = None
    error: BaseException | None = None

    def get(self) -> Any:
        if self.error is not None:
            raise self.error
        return self.value

    def describe_error(self) -> str:
        e = self.error
        return (
            f"{type(e).__name__}: {str(e).strip().splitlines()[-1] if str(e).strip() else ''}"
        ).rstrip(": ")


def check_engine(engine: str, address: str | None) -> None:
    """For a command's config: a bad choice, or Ray missing, is refused before anything is
    written."""
    if engine not in ENGINES:
        raise UserError(f"--engine {engine!r}: expected one of {', '.join(ENGINES)}")
    if address is not None and engine != "ray":
        raise UserError("--ray-address needs --engine ray")
    if engine == "ray":
        import_ray()


def map_results(
    fn: Callable[[Any], Any],
    items: Iterable[Any],
    workers: int,
    engine: str = "local",
    address: str | None = None,
    start_method: str = "spawn",
    *,
    ordered: bool = False,
) -> Iterator[Done]:
    """`fn` over `items`, each result as soon as it is ready, or with `ordered` in item order
    (held back until the earlier ones are in; locally at most two per worker ahead, for results
    too large to queue). `start_method` is for local processes: spawn for code that holds
    threads a forked child must not inherit (Open3D)."""
    return _schedule(fn, list(items), workers, engine, address, start_method, ordered=ordered)


map_unordered = map_results  # generate: trials land as they finish
map_ordered = functools.partial(map_results, ordered=True)  # ingest: datasets in source order


def _schedule(
    fn,
    items: list,
    workers: int,
    engine: str,
    address: str | None,
    start_method: str,
    ordered: bool,
) -> Iterator[Done]:
    check_engine(engine, address)
    if not items:
        return
    if engine == "local" and (workers <= 1 or len(items) == 1):
        for i, item in enumerate(items):
            yield _inline(fn, i, item)
        return
    backend = (
        _Local(min(workers, len(items)), start_method)
        if engine == "local"
        else _Ray(workers, address)
    )
    # Ray queues on the cluster, which may have more CPUs than `workers`: hand it everything.
    window = 2 * max(1, workers) if engine == "local" else len(items)
    pending: dict[Any, int] = {}
    held: dict[int, Done] = {}
    submitted = yielded = 0
    with backend:
        try:
            while yielded < len(items):
                limit = (yielded if ordered else submitted - len(pending)) + window
                while submitted < len(items) and submitted < limit:
                    pending[backend.submit(fn, items[submitted])] = submitted
                    submitted += 1
                for handle in backend.wait_any(list(pending)):
                    done = backend.result(handle, pending.pop(handle))
                    if not ordered:
                        yielded += 1
                        yield done
                    else:
                        held[done.index] = done
                while ordered and yielded in held:
                    yield held.pop(yielded)
                    yielded += 1
        finally:
            if pending:
                backend.cancel(list(pending))


def _inline(fn, index: int, item) -> Done:
    try:
        return Done(index, fn(item))
    except Exception as e:  # noqa: BLE001 — reported per item, like a worker's
        return Done(index, error=e)


class _Local:
    def __init__(self, workers: int, start_method: str):
        self.pool = futures.ProcessPoolExecutor(
            max(1, workers), mp_context=get_context(start_method)
        )

    def __enter__(self) -> _Local:
        return self

    def __exit__(self, *exc: object) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)

    def submit(self, fn, item) -> futures.Future:
        try:
            return self.pool.submit(fn, item)
        except BrokenProcessPool as e:  # a worker was killed: this item cannot run either
            failed: futures.Future = futures.Future()
            failed.set_exception(e)
            return failed

    def wait_any(self, handles: list[futures.Future]) -> list[futures.Future]:
        done, _ = futures.wait(handles, return_when=futures.FIRST_COMPLETED)
        return [h for h in handles if h in done]  # submission order among those ready

    def result(self, handle: futures.Future, index: int) -> Done:
        error = handle.exception()
        return Done(index, error=error) if error is not None else Done(index, handle.result())

    def cancel(self, handles: list[futures.Future]) -> None:
        for h in handles:
            h.cancel()  # the running ones finish; __exit__ waits for them


def import_ray():
    try:
        import ray
    except ImportError:
        raise UserError(
            "--engine ray needs Ray, an optional extra: pip install -e .[ray]"
        ) from None
    return ray


def start_ray(workers: int, address: str | None) -> bool:
    """Connect to Ray: a local instance of `workers` CPUs (address None) or a cluster; quiet
    (no dashboard, warnings only). Returns False when this process was connected already."""
    ray = import_ray()
    if ray.is_initialized():
        return False
    quiet = {"include_dashboard": False, "logging_level": logging.WARNING, "log_to_driver": False}
    try:
        if address is None:  # "local": a new instance, never a cluster a `ray start` left behind
            ray.init(address="local", num_cpus=max(1, workers), **quiet)
        else:
            ray.init(address=address, **quiet)
    except (ConnectionError, RuntimeError, ValueError) as e:
        where = "a local Ray instance" if address is None else f"the Ray cluster at {address}"
        raise UserError(f"cannot start {where}: {str(e).strip().splitlines()[0]}") from None
    return True


class _Ray:
    def __init__(self, workers: int, address: str | None):
        self.ray = import_ray()
        self.started = start_ray(workers, address)
        self.tasks: dict[Callable, Any] = {}

    def __enter__(self) -> _Ray:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.started:
            self.ray.shutdown()

    def submit(self, fn, item):
        if fn not in self.tasks:
            self.tasks[fn] = self.ray.remote(
                num_cpus=1, max_retries=RAY_RETRIES_ON_CRASH, retry_exceptions=False
            )(fn)
        return self.tasks[fn].remote(item)

    def wait_any(self, handles: list) -> list:
        ready, _ = self.ray.wait(handles, num_returns=1)
        return ready

    def result(self, handle, index: int) -> Done:
        try:
            return Done(index, self.ray.get(handle))
        except self.ray.exceptions.RayTaskError as e:  # the task raised: report its own exception
            return Done(
                index, error=e.cause if isinstance(getattr(e, "cause", None), BaseException) else e
            )
        except self.ray.exceptions.RayError as e:  # its worker died, the object was lost, ...
            return Done(index, error=e)

    def cancel(self, handles: list) -> None:
        for h in handles:
            self.ray.cancel(h, force=True)
        # a force-cancelled task's worker is killed; wait until each is gone before the caller
        # removes temporaries it may have been writing
        self.ray.wait(handles, num_returns=len(handles), timeout=30)
