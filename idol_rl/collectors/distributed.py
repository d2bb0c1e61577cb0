"""Candidate collection on Ray: the workers of a :class:`MultiCandidateCollector` as Ray actors.

:class:`RayCandidateCollector` is a :class:`MultiCandidateCollector` whose workers are Ray
actors (1 CPU each), on a local Ray or on a cluster (``ray.init(address=...)``, through
:func:`idol_rl.data.distributed.ray_session`: the one place idol-rl starts or joins Ray). Each
actor holds its own :class:`~idol_rl.collectors.CandidateCollector` built by
``create_collector_fn``; the main process keeps the reference collector (visiting order,
counts, checkpoint state) and sends batch ``n`` to actor ``n % num_workers``, so the batches
are the multi-process collector's, bit for bit on CPU at the same thread count, weight updates
included.

Why not :class:`torchrl.collectors.distributed.RayCollector`: it builds each remote collector
as ``collector_class(create_env_fn, policy=..., total_frames=-1, ...)`` (an environment
collector), lets every remote collector iterate its own order (``next.remote()``), and yields
either one stacked batch of all workers (sync) or whichever batch finishes first (async). The
candidate collector has no environment and its determinism rests on one order of batches
owned by the main process; so here the actors only run ``CandidateCollector.collect(idx,
draw)`` for the batches the reference collector hands out.

Weights: ``update_policy_weights_`` puts the state dict into Ray's object store once
(``ray.put``, not once per actor) and every batch sent afterwards carries a reference to it
(with a version number: an actor fetches and loads the weights only when the version
changes). The batches already sent keep the weights of their time, as the multi-process
collector's in-flight batches do; and since a batch carries everything it depends on (rows,
draw number, weights), a restarted actor redoes it exactly.

Actors that die (killed, out of memory) are restarted by Ray up to ``max_retries`` times,
their unfinished batches retried (``max_restarts`` / ``max_task_retries``); past that, or with
``max_retries`` = 0, iteration raises a RuntimeError naming the worker.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable

import torch
from tensordict import TensorDictBase

from idol_rl.collectors.candidate import CandidateCollector
from idol_rl.collectors.multi import MultiCandidateCollector
from idol_rl.data.distributed import Backend, ray_session


class _CollectorActor:
    """One Ray worker: a CandidateCollector and the version of the weights its policy holds."""

    def __init__(self, create_collector_fn: Callable[[], CandidateCollector], num_threads: int):
        if num_threads > 0:
            torch.set_num_threads(num_threads)
        self.collector = create_collector_fn()
        self.version = -1  # the weights it was built with; every batch carries the ones to use

    def ready(self) -> int:
        import os

        return os.getpid()

    def collect(self, draw: int, idx: torch.Tensor, weights: tuple) -> TensorDictBase:
        """Batch ``draw`` (rows ``idx``) with the weights ``(version, [ref])`` (the reference is
        nested in a list so that Ray passes it unresolved: fetched only when the version changed)."""
        version, (ref,) = weights
        if version != self.version:
            import ray

            self.collector._maybe_fallback_update(ray.get(ref))
            self.version = version
        return self.collector.collect(idx, draw=draw)


class RayCandidateCollector(MultiCandidateCollector):
    """Collect with ``num_workers`` Ray actors; outputs equal :class:`MultiCandidateCollector`'s.

    Args:
        create_collector_fn: builds the :class:`CandidateCollector` (no arguments); called once
            here and once in each actor (and again in an actor Ray restarts), so it must be
            picklable and cheap (scenes and features memory-mapped: on a cluster, at a path
            every node reads).
        num_workers: Ray actors (>= 1), 1 CPU each.
        address: Ray's ``ray.init(address=...)``: None starts a local Ray of ``num_workers``
            CPUs, "auto" joins the cluster of this machine (``ray start --head``),
            "ray://HOST:10001" a remote one. A Ray already initialised in this process is used
            as it is (and left running by :meth:`shutdown`).
        max_retries: restarts of an actor that died (and retries of its unfinished batches);
            0: a dead actor is an error.
        num_threads: torch threads of each actor; None: this process's count.
        start_timeout: seconds to wait for the actors to build their collectors.
        config_keys: the prefix of the configuration keys these options come from, which the
            errors name (fine-tuning passes "collector.": ``collector.ray.address=...``).

    Ray is started (or joined) here; a bad address or a missing Ray raises
    :class:`~idol_rl.data.distributed.ShardError` (a ValueError) before any worker starts.
    """

    def __init__(self, create_collector_fn: Callable[[], CandidateCollector], *, num_workers: int, address: str | None = None,
                 max_retries: int = 3, num_threads: int | None = None, start_timeout: float = 300.0, config_keys: str = ""):
        self.backend = Backend("ray", int(num_workers), address, int(max_retries), config_keys)
        self._session = contextlib.ExitStack()
        self._actors: list = []
        self._weights = None  # (version, [ObjectRef]) of the weights the next batch is collected with
        self._create_ref = None  # the ObjectRef of create_collector_fn the actors were built from
        # Ray first: a missing Ray or a bad address is refused before the reference collector is built
        self._ray = self._session.enter_context(ray_session(self.backend))
        try:
            super().__init__(create_collector_fn, num_workers=num_workers, num_threads=num_threads, start_timeout=start_timeout)
        except BaseException:
            self._session.close()  # a Ray started here is shut down
            raise

    # -- workers: Ray actors ------------------------------------------------------------------
    def _running(self) -> bool:
        return bool(self._actors)

    def _start_workers(self) -> None:
        ray = self._ray
        retries = self.backend.max_retries
        actor = ray.remote(num_cpus=1, max_restarts=retries, max_task_retries=retries)(_CollectorActor)
        # once in the object store, not once per actor; held until the actors stop: Ray re-reads an
        # actor's constructor arguments when it restarts it, and a freed one fails the restart
        # (ReferenceCountingAssertionError in the restarted actor's __init__)
        self._create_ref = ray.put(self.create_collector_fn)
        self._actors = [actor.remote(self._create_ref, self.num_threads) for _ in range(self.num_workers)]
        ready = [a.ready.remote() for a in self._actors]
        for w, ref in enumerate(ready):
            self._get(w, ref, timeout=self.start_timeout)

    def _submit(self, w: int, draw: int, idx: torch.Tensor):
        return w, self._actors[w].collect.remote(draw, idx, self._weights)

    def _result(self, ticket) -> TensorDictBase:
        return self._get(*ticket)

    def _push_weights(self, state: dict) -> None:
        version = 0 if self._weights is None else self._weights[0] + 1
        self._weights = (version, [self._ray.put(state)])

    def _stop_workers(self, timeout: float | None) -> None:
        for actor in self._actors:
            with contextlib.suppress(Exception):  # already dead, or Ray already shut down
                self._ray.kill(actor, no_restart=True)
        self._actors, self._weights, self._create_ref = [], None, None
        self._session.close()  # ray.shutdown() when the Ray was started here

    def _get(self, w: int, ref, timeout: float | None = None):
        from ray.exceptions import GetTimeoutError, RayActorError, RayTaskError

        try:
            return self._ray.get(ref, timeout=timeout)
        except GetTimeoutError:
            raise TimeoutError(f"RayCandidateCollector: worker {w} did not answer within {timeout:.0f} s") from None
        except RayTaskError as err:
            raise RuntimeError(f"RayCandidateCollector: worker {w} failed:\n{err}") from None
        except RayActorError as err:
            retries = self.backend.max_retries
            option = f"{self.backend.keys}ray.max_retries" if self.backend.keys else "max_retries"  # a config key, or this argument
            raise RuntimeError(f"RayCandidateCollector: worker {w} died and was not restarted ({option}={retries}"
                               f"{': every restart used' if retries else ''}):\n{err}") from None
