"""The leaderboard manifest (``manifest.json``), validated (see ``leaderboard/README.md``)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any, Dict, List, Optional, Tuple

from ..config import Metric, Protocol
from ..errors import InputError

__all__ = ["Entry", "PublishedRow", "Manifest", "load_manifest"]

METRICS = tuple(m.value for m in Metric)


@dataclasses.dataclass(frozen=True)
class Entry:
    """A scored entry: a prediction file and what it is."""

    name: str
    predictions: str  # absolute path
    base_model: str = ""
    training: str = ""
    fusion: str = ""
    trainable_params: Optional[int] = None
    lambda_: Optional[float] = None
    notes: str = ""


@dataclasses.dataclass(frozen=True)
class PublishedRow:
    """Numbers copied from a paper: shown beside scored entries, never rescored."""

    name: str
    metrics: Dict[str, float]
    trainable_params: str = ""
    lambda_: Optional[float] = None
    notes: str = ""


@dataclasses.dataclass(frozen=True)
class Manifest:
    path: str
    title: str
    note: str
    synthetic: bool
    ground_truth: str
    split: Optional[str]
    point_interval: Optional[int]
    protocols: Tuple[Protocol, ...]
    baseline: str
    entries: Tuple[Entry, ...]
    resamples: int
    seed: int
    close_far_x_m: float
    published_source: str
    published_protocol: str
    published_baseline: Optional[str]
    published: Tuple[PublishedRow, ...]

    @property
    def folder(self) -> str:
        return os.path.dirname(self.path)


def _fail(path: str, field: str, message: str):
    raise InputError(message, source=path, field=field)


def _get(d: Dict[str, Any], key: str, kind, path: str, field: str, default=None, required=False):
    if key not in d or d[key] is None:
        if required:
            _fail(path, f"{field}{key}", "missing")
        return default
    v = d[key]
    if kind is float and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if not isinstance(v, kind) or (kind in (int, float) and isinstance(v, bool)):
        _fail(path, f"{field}{key}", f"expected {getattr(kind, '__name__', kind)}, got {type(v).__name__}")
    return v


def load_manifest(folder) -> Manifest:
    """Read and validate ``<folder>/manifest.json``."""
    path = os.path.join(os.fspath(folder), "manifest.json")
    try:
        with open(path) as fh:
            raw = json.load(fh)
    except FileNotFoundError:
        raise InputError("no manifest.json in this folder", source=os.fspath(folder)) from None
    except ValueError as exc:
        raise InputError(f"not valid JSON ({exc})", source=path) from None
    if not isinstance(raw, dict):
        _fail(path, "", "expected a JSON object")
    base = os.path.dirname(os.path.abspath(path))
    known = {"title", "note", "synthetic", "ground_truth", "split", "point_interval", "protocols", "baseline",
             "entries", "bootstrap", "close_far_x_m", "published"}
    for k in raw:
        if k not in known:
            _fail(path, k, f"unknown key; expected one of {', '.join(sorted(known))}")
    gt = _get(raw, "ground_truth", str, path, "", required=True)
    protocols = raw.get("protocols", ["v1.0", "v1.1"])
    if not isinstance(protocols, list) or not protocols:
        _fail(path, "protocols", "expected a non-empty list of 'v1.0' / 'v1.1'")
    try:
        protos = tuple(Protocol(p) for p in protocols)
    except ValueError:
        _fail(path, "protocols", f"expected 'v1.0' and/or 'v1.1', got {protocols!r}")
    entries: List[Entry] = []
    names = set()
    raw_entries = raw.get("entries", [])
    if not isinstance(raw_entries, list):
        _fail(path, "entries", "expected a list")
    for i, e in enumerate(raw_entries):
        f = f"entries[{i}]."
        if not isinstance(e, dict):
            _fail(path, f"entries[{i}]", "expected an object")
        name = _get(e, "name", str, path, f, required=True)
        if name in names:
            _fail(path, f + "name", f"duplicate entry name {name!r}")
        names.add(name)
        pred = _get(e, "predictions", str, path, f, required=True)
        pred_path = os.path.normpath(os.path.join(base, pred))
        if not os.path.exists(pred_path):
            _fail(path, f + "predictions", f"no such file: {pred_path}")
        params = _get(e, "trainable_params", int, path, f)
        lam = _get(e, "lambda", float, path, f)
        entries.append(Entry(
            name=name, predictions=pred_path, base_model=_get(e, "base_model", str, path, f, ""),
            training=_get(e, "training", str, path, f, ""), fusion=_get(e, "fusion", str, path, f, ""),
            trainable_params=params, lambda_=lam, notes=_get(e, "notes", str, path, f, ""),
        ))
    baseline = _get(raw, "baseline", str, path, "", default=entries[0].name if entries else "")
    if entries and baseline not in names:
        _fail(path, "baseline", f"names no entry ({baseline!r}); expected one of {', '.join(sorted(names))}")
    boot = raw.get("bootstrap", {}) or {}
    if not isinstance(boot, dict):
        _fail(path, "bootstrap", "expected an object with 'resamples' and 'seed'")
    resamples = _get(boot, "resamples", int, path, "bootstrap.", 1000)
    seed = _get(boot, "seed", int, path, "bootstrap.", 0)
    if resamples < 0:
        _fail(path, "bootstrap.resamples", "must not be negative")

    pub = raw.get("published", {}) or {}
    if not isinstance(pub, dict):
        _fail(path, "published", "expected an object with 'source', 'protocol', 'baseline' and 'rows'")
    rows: List[PublishedRow] = []
    pub_names = set()
    for i, r in enumerate(pub.get("rows", []) or []):
        f = f"published.rows[{i}]."
        if not isinstance(r, dict):
            _fail(path, f"published.rows[{i}]", "expected an object")
        name = _get(r, "name", str, path, f, required=True)
        pub_names.add(name)
        metrics = {}
        for m in METRICS:
            v = _get(r, m, float, path, f, required=True)
            if not (math.isfinite(v) and 0 <= v <= 1):
                _fail(path, f + m, f"expected a number in [0, 1], got {v}")
            metrics[m] = v
        rows.append(PublishedRow(name=name, metrics=metrics,
                                 trainable_params=str(_get(r, "trainable_params", (str, int), path, f, "")),
                                 lambda_=_get(r, "lambda", float, path, f), notes=_get(r, "notes", str, path, f, "")))
    pub_base = _get(pub, "baseline", str, path, "published.", rows[0].name if rows else None)
    if rows and pub_base not in pub_names:
        _fail(path, "published.baseline", f"names no published row ({pub_base!r})")
    return Manifest(
        path=os.path.abspath(path),
        title=_get(raw, "title", str, path, "", "Leaderboard"),
        note=_get(raw, "note", str, path, "", ""),
        synthetic=bool(_get(raw, "synthetic", bool, path, "", False)),
        ground_truth=os.path.normpath(os.path.join(base, gt)),
        split=_get(raw, "split", str, path, ""),
        point_interval=_get(raw, "point_interval", int, path, ""),
        protocols=protos,
        baseline=baseline,
        entries=tuple(entries),
        resamples=resamples,
        seed=seed,
        close_far_x_m=_get(raw, "close_far_x_m", float, path, "", 25.0),
        published_source=_get(pub, "source", str, path, "published.", ""),
        published_protocol=_get(pub, "protocol", str, path, "published.", "not stated"),
        published_baseline=pub_base,
        published=tuple(rows),
    )
