"""Several collector processes: scenes sharded across workers, each scoring its own batches.

:class:`MultiCandidateCollector` is a :class:`torchrl.collectors.BaseCollector` that drives
``num_workers`` worker processes (torch.multiprocessing, spawn), each holding its own
:class:`~idol_rl.collectors.CandidateCollector` built by ``create_collector_fn`` (its own
memory-mapped scenes, policy and :class:`PDMScorer`). The main process keeps a reference
collector built by the same function: it owns the visiting order, the count of collected
scenes and the checkpoint state, so the batches are the single-process collector's batches
(same seed, same order, same batch composition, same per-batch perturbation seed). Batch
``n`` goes to worker ``n % num_workers``; ``num_workers`` batches are kept in flight (the
workers collect while the caller trains on the batch just yielded), and they are yielded in
order, so the output equals the single-process collector's
(bit for bit on CPU) as long as no weights are pushed in between.

Weights reach every worker through ``update_policy_weights_`` (a state dict sent down each
worker's pipe): a worker applies it before the next batch it is asked for, so the
``num_workers`` batches already in flight were proposed with the previous weights - the
label lag of asynchronous collection, deterministic because the order of commands in the
pipes is (it does not depend on timing).

``state_dict`` waits for the batches in flight and stores them, so a resumed run yields
exactly what the uninterrupted one would have. Call ``shutdown`` when done (the workers are
joined; a test must not leave them running).
"""

from __future__ import annotations

import traceback
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator

import torch
import torch.multiprocessing as mp
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import BaseCollector
from torchrl.data.utils import CloudpickleWrapper

from idol_rl.collectors.candidate import CandidateCollector, weights_state_dict


def _worker(conn, create_collector_fn, num_threads: int) -> None:
    """Worker loop: ``("collect", (draw, idx))`` -> ``("data", TensorDict)``; ``("weights", state)``
    loads them into the policy; ``("close", None)`` exits. Errors go back as ``("error", text)``."""
    try:
        if num_threads > 0:
            torch.set_num_threads(num_threads)
        collector = create_collector_fn()
        conn.send(("ready", None))
        while True:
            cmd, payload = conn.recv()
            if cmd == "collect":
                draw, idx = payload
                conn.send(("data", collector.collect(idx, draw=draw)))
            elif cmd == "weights":
                collector._maybe_fallback_update(payload)
            elif cmd == "close":
                break
            else:
                raise ValueError(f"unknown command {cmd!r}")
    except (KeyboardInterrupt, EOFError):
        pass
    except Exception:  # noqa: BLE001 - reported to the main process, which raises
        conn.send(("error", traceback.format_exc()))
    finally:
        conn.close()


class MultiCandidateCollector(BaseCollector):
    """Collect with ``num_workers`` processes; outputs equal :class:`CandidateCollector`'s.

    Args:
        create_collector_fn: builds the :class:`CandidateCollector` (no arguments). Called
            once in the main process (order and state) and once in each worker, so it must
            be picklable (wrapped in :class:`torchrl.data.utils.CloudpickleWrapper`: a
            closure or lambda works) and cheap to call (scenes and features memory-mapped).
        num_workers: worker processes (>= 1).
        num_threads: torch threads of each worker; None: the main process's count (results are
            bitwise equal to an in-process collector's only at the same thread count).
        start_timeout: seconds to wait for a worker to build its collector.
    """

    def __init__(self, create_collector_fn: Callable[[], CandidateCollector], *, num_workers: int, num_threads: int | None = None,
                 start_timeout: float = 300.0):
        super().__init__()
        if int(num_workers) < 1:
            raise ValueError(f"num_workers must be >= 1, got {num_workers}")
        self.create_collector_fn = CloudpickleWrapper(create_collector_fn)
        self.reference = self.create_collector_fn()
        if not isinstance(self.reference, CandidateCollector):
            raise TypeError(f"create_collector_fn must return a CandidateCollector, got {type(self.reference).__name__}")
        self.num_workers, self.start_timeout = int(num_workers), float(start_timeout)
        self.num_threads = torch.get_num_threads() if num_threads is None else int(num_threads)
        ref = self.reference
        self.total_frames, self.frames_per_batch, self.requested_frames_per_batch = ref.total_frames, ref.batch_size, ref.batch_size
        self.trajs_per_batch = None
        self.replay_write_mode = "frames"
        self._weight_updater = None
        self._weight_sync_schemes = None
        self._ready: deque[TensorDictBase] = deque()  # collected, not yet yielded (restored from a checkpoint)
        self._inflight: deque = deque()  # the ticket of each batch sent (its worker here), oldest first
        self._pipes: list = []
        self._procs: list = []
        self._shutdown = False

    # -- workers (the transport; a subclass replaces these five methods) ----------------------
    def _running(self) -> bool:
        return bool(self._procs)

    def _start_workers(self) -> None:
        ctx = mp.get_context("spawn")
        for w in range(self.num_workers):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, self.create_collector_fn, self.num_threads), daemon=True,
                               name=f"MultiCandidateCollector-{w}")
            proc.start()
            child.close()
            self._pipes.append(parent)
            self._procs.append(proc)
        for w in range(self.num_workers):
            self._receive(w, "ready", timeout=self.start_timeout)

    def _submit(self, w: int, draw: int, idx: torch.Tensor):
        """Ask worker ``w`` for batch ``draw`` (rows ``idx``); returns the ticket :meth:`_result` redeems."""
        self._pipes[w].send(("collect", (draw, idx)))
        return w

    def _result(self, ticket) -> TensorDictBase:
        return self._receive(ticket, "data")

    def _push_weights(self, state: dict) -> None:
        """Every worker applies ``state`` before the next batch it is asked for."""
        for pipe in self._pipes:
            pipe.send(("weights", state))

    def _stop_workers(self, timeout: float | None) -> None:
        for pipe in self._pipes:
            try:
                pipe.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout if timeout is not None else 10.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(5.0)
        for pipe in self._pipes:
            pipe.close()
        self._pipes, self._procs = [], []

    def _start(self) -> None:
        if self._running():
            return
        self._start_workers()
        # a policy whose weights changed since construction (update_policy_weights_ or a
        # resumed checkpoint) reaches the fresh workers before their first batch
        self._push_weights(self.reference.policy_weights())

    def _receive(self, w: int, expected: str, timeout: float | None = None):
        pipe = self._pipes[w]
        if timeout is not None and not pipe.poll(timeout):
            raise TimeoutError(f"MultiCandidateCollector: worker {w} did not answer within {timeout:.0f} s")
        try:
            kind, payload = pipe.recv()
        except EOFError as err:
            raise RuntimeError(f"MultiCandidateCollector: worker {w} died (exit code {self._procs[w].exitcode})") from err
        if kind == "error":
            raise RuntimeError(f"MultiCandidateCollector: worker {w} failed:\n{payload}")
        if kind != expected:
            raise RuntimeError(f"MultiCandidateCollector: worker {w} sent {kind!r}, expected {expected!r}")
        return payload

    def _remaining(self) -> int | None:
        ref = self.reference
        return None if ref.total_frames < 0 else ref.total_frames - ref._collected

    def _dispatch(self) -> bool:
        """Send the reference collector's next batch to its worker; False when all are sent."""
        ref = self.reference
        left = self._remaining()
        if left is not None and left <= 0:
            return False
        idx = ref._next_indices()
        if left is not None:
            idx = idx[:left]
        self._inflight.append(self._submit(ref._batches % self.num_workers, ref._batches, idx))
        ref._collected += idx.numel()
        ref._batches += 1
        return True

    def _fill(self) -> None:
        while len(self._inflight) < self.num_workers and self._dispatch():
            pass

    def _drain(self) -> None:
        """Wait for every batch in flight and keep it (in order) for the next yields."""
        while self._inflight:
            self._ready.append(self._result(self._inflight.popleft()))

    # -- BaseCollector interface --------------------------------------------------------------
    def iterator(self) -> Iterator[TensorDictBase]:
        if self._shutdown:
            raise RuntimeError(f"{type(self).__name__} was shut down")
        self._start()
        while True:
            self._fill()
            if self._ready:
                out = self._ready.popleft()
            elif self._inflight:
                out = self._result(self._inflight.popleft())
            else:
                return
            self._fill()  # the workers go on while the caller uses this batch
            if self.post_collect_hook is not None:
                self.post_collect_hook(out)
            yield out

    def _maybe_fallback_update(self, policy_or_weights=None, *, model_id=None) -> None:
        """Send the given module's (or state dict's / TensorDict's) weights to every worker
        (applied before its next batch) and load them into the reference policy."""
        if policy_or_weights is None:
            raise RuntimeError("update_policy_weights_: give the trained policy or its weights")
        state = {k: v.detach().cpu().clone() for k, v in weights_state_dict(policy_or_weights).items()}
        self.reference._maybe_fallback_update(state)
        if self._running():
            self._push_weights(state)

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        if self._running():
            raise RuntimeError(f"{type(self).__name__}.set_seed: call it before the first batch")
        return self.reference.set_seed(seed, static_seed)

    def state_dict(self) -> OrderedDict:
        """The reference collector's state (order, counts, policy weights) and the batches
        collected but not yet yielded (waits for the ones in flight)."""
        self._drain()
        state = self.reference.state_dict()
        # plain data (nested dicts of tensors), so a checkpoint loads with torch.load(weights_only=True)
        state["pending"] = [{"batch_size": list(td.batch_size), "data": td.to_dict()} for td in self._ready]
        return state

    def load_state_dict(self, state_dict: OrderedDict) -> None:
        if self._inflight:
            raise RuntimeError(f"{type(self).__name__}.load_state_dict: batches are in flight; load before collecting")
        state = OrderedDict(state_dict)
        pending = state.pop("pending", [])
        self.reference.load_state_dict(state)
        self._ready = deque(p if isinstance(p, TensorDictBase) else TensorDict(p["data"], batch_size=p["batch_size"]) for p in pending)
        if self._running():
            self._push_weights(self.reference.policy_weights())

    def shutdown(self, timeout: float | None = None, close_env: bool = True, raise_on_error: bool = True) -> None:
        """Stop and join the workers (terminated if they do not exit within ``timeout`` s)."""
        if self._shutdown:
            return
        self._shutdown = True
        self._stop_workers(timeout)
        self._inflight.clear()
        self.reference.shutdown()

    def __del__(self):
        try:
            self.shutdown()
        except Exception:  # noqa: BLE001 - interpreter exit: nothing left to report to
            pass

    def __repr__(self) -> str:
        return f"{type(self).__name__}(num_workers={self.num_workers}, reference={self.reference!r})"
