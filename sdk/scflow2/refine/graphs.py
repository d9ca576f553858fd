"""Thin typed wrappers around the three ONNX Runtime sessions, each returning a frozen
dataclass of named outputs. Loading checks files, hashes and the graphs' input/output names
and static shapes against the manifest, so a mismatch fails at load time, never in refine."""

from __future__ import annotations

import hashlib
import os
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from ..errors import ModelLoadError
from .manifest import GRAPH_NAMES, Manifest


# threads=None (default): every session of the process shares ONE onnxruntime thread pool of
# min(2, cores) threads. Measured on the 2-core target, refine at 8 iterations: 58-60 ms shared
# pool of 2, 68-71 ms one thread per session, 108 ms two threads per session (each session's
# spinning pool fights the others and numpy). threads=N: per-session pools of N threads, as long
# as no shared pool exists in the process (onnxruntime then refuses them; the shared one is used).
SHARED_POOL_THREADS = min(2, os.cpu_count() or 1)
_SHARED_POOL: dict = {"ready": None, "per_session_made": False}  # ready: None = not tried, True / False
_SHARED_POOL_LOCK = threading.Lock()


def _shared_pool() -> bool:
    """Create the process-wide thread pool once. It must precede every other session of the
    process (measured: created after one, the shared sessions ran 1.9x slower), so once a
    per-session pool has been made here it is not attempted and sessions get 1 thread each."""
    with _SHARED_POOL_LOCK:
        if _SHARED_POOL["ready"] is None and _SHARED_POOL["per_session_made"]:
            _SHARED_POOL["ready"] = False
        if _SHARED_POOL["ready"] is None:
            try:
                from onnxruntime.capi import _pybind_state

                _pybind_state.set_global_thread_pool_sizes(SHARED_POOL_THREADS, 1)
                _SHARED_POOL["ready"] = True
            except Exception:  # older/newer onnxruntime or environment already created
                _SHARED_POOL["ready"] = False
        return bool(_SHARED_POOL["ready"])


@dataclass(frozen=True)
class EncoderOut:
    corr: tuple[np.ndarray, np.ndarray, np.ndarray]
    h0: np.ndarray
    inp: np.ndarray


@dataclass(frozen=True)
class IterationOut:
    h: np.ndarray
    ae: np.ndarray
    field: np.ndarray
    aux_flow: np.ndarray
    dx_global: np.ndarray
    confidence: np.ndarray | None = None  # (B,) mean GN weight in (0, 1); None for models exported without it


_ITERATION_FIELDS = {"h_out": "h", "ae_out": "ae", "field": "field", "aux_flow": "aux_flow",
                     "dx_global": "dx_global", "confidence": "confidence"}


@dataclass(frozen=True)
class PoseHeadOut:
    rot6d: np.ndarray
    dt: np.ndarray


def _session(path: Path, spec, providers, threads: int | None, opt_level) -> ort.InferenceSession:
    if not path.exists():
        raise ModelLoadError(f"graph file {path} is missing; re-export the model folder.")
    data = path.read_bytes()
    if hashlib.sha256(data).hexdigest() != spec.sha256:
        raise ModelLoadError(f"graph file {path} does not match the manifest's sha256 (truncated or replaced?); re-export.")
    so = ort.SessionOptions()
    so.graph_optimization_level = opt_level
    if (threads is None and _shared_pool()) or _SHARED_POOL["ready"]:
        # once the shared pool exists onnxruntime refuses per-session pools: threads=N is then
        # served by the shared pool (Graphs.threads says so)
        so.use_per_session_threads = False
    else:
        so.intra_op_num_threads = threads or 1
        so.inter_op_num_threads = 1
        _SHARED_POOL["per_session_made"] = True
    try:
        sess = ort.InferenceSession(data, so, providers=providers)
    except Exception as exc:  # onnxruntime raises several types for corrupt graphs
        raise ModelLoadError(f"onnxruntime cannot load {path}: {exc}") from exc
    ins = {i.name: i.shape for i in sess.get_inputs()}
    outs = {o.name: o.shape for o in sess.get_outputs()}
    for kind, have, want in (("inputs", ins, spec.inputs), ("outputs", outs, spec.outputs)):
        if set(have) != set(want):
            raise ModelLoadError(f"{path.name}: graph {kind} {sorted(have)} differ from the manifest's {sorted(want)}.")
        for name, shape in want.items():
            static = [d for d in shape[1:]]
            got = list(have[name][1:])
            if len(shape) != len(have[name]) or any(isinstance(a, int) and a != b for a, b in zip(static, got)):
                raise ModelLoadError(f"{path.name}: {name} has shape {have[name]}, the manifest says {shape}.")
    return sess


class Graphs:
    """The encoder, iteration and pose-head sessions of one model folder."""

    def __init__(self, folder: Path, manifest: Manifest, providers=None, threads: int | None = None,
                 opt_level=ort.GraphOptimizationLevel.ORT_ENABLE_ALL):
        available = ort.get_available_providers()
        if isinstance(providers, (str, tuple)):
            raise ModelLoadError(f"providers must be a list (of names or (name, options) pairs), got {providers!r}.")
        providers = list(providers or ["CPUExecutionProvider"])
        for p in providers:  # as onnxruntime takes them: a name, or a (name, options) pair
            if not (isinstance(p, str) or (isinstance(p, tuple) and len(p) == 2 and isinstance(p[0], str)
                                           and isinstance(p[1], dict))):
                raise ModelLoadError(f"providers entries must be names or (name, options dict) pairs, got {p!r}.")
        bad = [n for n in (p if isinstance(p, str) else p[0] for p in providers) if n not in available]
        if bad:
            raise ModelLoadError(f"execution provider(s) {bad} are not available in this onnxruntime "
                                 f"(available: {available}); pass providers=['CPUExecutionProvider'].")
        self.threads = None
        self.sessions = {g: _session(Path(folder) / manifest.graphs[g].file, manifest.graphs[g], providers, threads, opt_level)
                         for g in GRAPH_NAMES}
        names = [o.name for o in self.sessions["iteration"].get_outputs()]
        unknown = sorted(set(names) - set(_ITERATION_FIELDS))
        if unknown or not set(_ITERATION_FIELDS) - {"confidence"} <= set(names):
            raise ModelLoadError(f"iteration graph outputs {names} are not the ones this SDK reads "
                                 f"({sorted(_ITERATION_FIELDS)}, confidence optional); re-export the model.")
        self._iteration_names = names
        # a model with fewer than 3 pyramid levels has no input for the padded ones
        self.iteration_inputs = frozenset(i.name for i in self.sessions["iteration"].get_inputs())
        if _SHARED_POOL["ready"]:
            self.threads = f"shared pool of {SHARED_POOL_THREADS}" + (
                f" (threads={threads} not applied: a shared pool already serves this process)" if threads else "")
        else:
            self.threads = f"per-session pools of {threads or 1}" + (
                "" if threads else " (the shared pool must come first in the process)")

    def encode(self, real_rgb, real_xyz, ren_rgb, ren_xyz) -> EncoderOut:
        c0, c1, c2, h0, inp = self.sessions["encoder"].run(
            None, {"real_rgb": real_rgb, "real_xyz": real_xyz, "ren_rgb": ren_rgb, "ren_xyz": ren_xyz})
        return EncoderOut((c0, c1, c2), h0, inp)

    def iterate(self, feeds: dict[str, np.ndarray]) -> IterationOut:
        sess = self.sessions["iteration"]
        names = self._iteration_names
        return IterationOut(**{_ITERATION_FIELDS[n]: v for n, v in zip(names, sess.run(names, feeds))})

    def pose_head(self, field: np.ndarray) -> PoseHeadOut:
        return PoseHeadOut(*self.sessions["pose_head"].run(None, {"field": field}))
