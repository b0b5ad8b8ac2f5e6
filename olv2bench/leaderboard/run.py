"""``olv2bench leaderboard FOLDER``: score every entry, bootstrap, render.

Scores are cached per entry in ``FOLDER/.cache`` under a key made of
everything that can change a number: the content of its prediction file and
of the ground truth (every file of a JSON tree), the split and point interval
the ground truth is read with, the protocols, the whole evaluation
configuration (tie order included), the close/far limit, the task, the
olv2bench version and the cache format. Adding an entry rescores only that
entry. Each entry carries checksums (see :mod:`.store`): a damaged, truncated
or edited entry is rescored with a warning, never used.

A manifest's ``task`` (centerline by default, lanesegment, or any registered
task) is checked against the ground truth and then every submission, all
before any is scored (a submission's task is read from as little of it as
its format allows), and its spec (:attr:`Manifest.spec`) chooses the metrics,
the evidence (:meth:`~olv2bench.tasks.TaskSpec.evidence`, through the parallel
workers), the cache's arrays (its evidence codec; a task without one is
scored without the cache) and the bootstrap (:func:`.bootstrap.resampler`).
Its ``breakdowns`` (default: centerline boards only) adds close/far,
intersection (where the GT carries its flags) and per-segment numbers, where
the task has them; they are cached in the entry's JSON payload (numbers
written by ``json`` read back bit for bit) and the cache key says whether
they were scored.

A manifest's ``frames`` (a frame list, as ``--frames``) chooses the GT frames
and its ``groups`` (a group map, as ``--groups``) adds a table per group (city)
with bootstrap intervals over that group's segments (:func:`group_tables`,
computed from the cached evidence); the digests of both files join the cache key.
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
import stat
import sys
import warnings
from typing import Any, Callable, Dict, List, Mapping, Optional, Tuple

import numpy as np

from .._version import __version__
from ..bounds import check_resamples
from ..config import FRAME_PARTS, Breakdowns, EvalConfig
from ..constants import MAX_TREE_ENTRIES, UNGROUPED_PART
from ..errors import InputError
from ..evaluator import OLV2BenchWarning, result_from_evidence
from ..frames.pairing import pair_frames
from ..frames.selection import GroupMap, group_labels
from ..frames.tasks import DEFAULT_TASK
from ..io import as_frame_list, as_group_map, open_ground_truth, open_predictions, predictions_task
from ..metrics.breakdown import has_intersection_flags
from ..parallel import evidence_for_pairs
from . import bootstrap as bs
from .manifest import Manifest, format_params, load_manifest, quote
from .render import PNG_NAME, write_outputs
from .rows import BreakdownRow, EntryRow, PublishedRow
from .store import CacheError, read_entry, write_entry

__all__ = ["run_leaderboard", "build_report", "MIN_SEGMENTS", "INTERVAL_DIGITS", "stable_interval", "cache_fields"]

#: Fewer segments than this and segment-level intervals are flagged as unreliable.
MIN_SEGMENTS = 10
#: Significant digits of a bootstrap interval's ends. Their last bits depend on the order of the resampled
#: sums (numpy's pairwise summation and SIMD width, the BLAS of a matrix product), which differs between numpy
#: versions and machines; 12 digits keep each end to about 1e-12 relative, far below any difference that
#: means something, and make the regenerated outputs the same bytes. Every other number (the metrics, their
#: deltas) is computed in a fixed order and kept whole: the board's numbers are those of ``score --json``.
INTERVAL_DIGITS = 12


def stable_interval(bounds) -> list:
    """An interval's ends rounded to :data:`INTERVAL_DIGITS` significant digits (see there)."""
    return [float(f"{float(v):.{INTERVAL_DIGITS}g}") if math.isfinite(v) else float(v) for v in bounds]


def _display(path: str, folder: str) -> str:
    return os.path.relpath(path, folder)


def _hash_file(path: str, h, folder: str) -> None:
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            raise InputError("not a regular file", source=_display(path, folder))
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except OSError as exc:
        raise InputError(f"cannot read ({exc.strerror or type(exc).__name__})", source=_display(path, folder)) from None


def _file_digest(path: str, folder: str) -> str:
    """SHA-256 of a file, or of every entry of a folder, which must stay inside ``folder``.

    A folder is walked entry by entry (sorted, depth first) and each one hashed as a record of its kind and
    path below ``path``: a file with the SHA-256 of its bytes, a symbolic link with its target (and then
    what it reaches, walked as if it were there: two links to one folder are hashed twice, under their own
    names), a folder with its name. Only a link back to a folder it lies in (a loop) is not walked again;
    its record says so. Repointing a link, renaming it or changing anything it reaches thus changes the
    digest. At most :data:`~olv2bench.constants.MAX_TREE_ENTRIES` entries are hashed.
    """
    h = hashlib.sha256()
    if not os.path.isdir(path):
        _hash_file(path, h, folder)
        return h.hexdigest()
    enc = lambda text: text.encode("utf-8", "surrogateescape")  # noqa: E731
    visited = 0
    stack: List[Tuple[str, str, Tuple[str, ...]]] = [("", path, (os.path.realpath(path),))]
    while stack:
        rel, full, above = stack.pop()
        try:
            names = sorted(os.listdir(full))
        except OSError as exc:
            raise InputError(f"cannot be listed ({exc.strerror or type(exc).__name__})",
                             source=_display(full, folder)) from None
        below: List[Tuple[str, str, Tuple[str, ...]]] = []
        for name in names:
            visited += 1
            if visited > MAX_TREE_ENTRIES:
                raise InputError(f"holds more than {MAX_TREE_ENTRIES:,} files, folders and links (the bound on "
                                 "what a cache key hashes)", source=_display(path, folder))
            item, item_rel = os.path.join(full, name), f"{rel}/{name}" if rel else name
            real = os.path.realpath(item)
            if os.path.commonpath([real, folder]) != folder:
                raise InputError("leads out of the leaderboard folder through a symbolic link",
                                 source=_display(item, folder))
            if os.path.islink(item):
                try:
                    target = os.readlink(item)
                except OSError as exc:
                    raise InputError(f"cannot read the link ({exc.strerror or type(exc).__name__})",
                                     source=_display(item, folder)) from None
                h.update(b"L" + enc(item_rel) + b"\0" + enc(target) + b"\0")
            if os.path.isdir(item):
                if real in above:
                    h.update(b"O" + enc(item_rel) + b"\0")  # a loop: the link's record above names it
                    continue
                h.update(b"D" + enc(item_rel) + b"\0")
                below.append((item_rel, item, above + (real,)))
            else:
                sub = hashlib.sha256()
                _hash_file(item, sub, folder)
                h.update(b"F" + enc(item_rel) + b"\0" + sub.digest())
        stack.extend(reversed(below))
    return h.hexdigest()


def cache_fields(manifest: Manifest, pred_digest: str, gt_digest: str) -> Dict[str, Any]:
    """Everything that can change an entry's numbers, as JSON-ready data (the cache key's input)."""
    return {
        "olv2bench": __version__,
        "task": manifest.spec.name,
        "predictions_sha256": pred_digest,
        "ground_truth_sha256": gt_digest,
        "split": manifest.split,
        "point_interval": manifest.point_interval,
        "protocols": [p.value for p in manifest.protocols],
        "configs": [EvalConfig(protocol=p, tie_order=manifest.tie_order).to_dict() for p in manifest.protocols],
        "close_far_x_m": manifest.close_far_x_m,
        "breakdowns": (["close-far", "intersection where the GT has its flags", "segment"]
                       if _has_breakdowns(manifest) else []),
        **_selection_fields(manifest),
        **_task_code_fields(manifest),
    }


def _task_code_fields(manifest: Manifest) -> Dict[str, Any]:
    """The cache key's digests of the modules outside olv2bench that score the board's task (a plug-in's: its
    evidence, aggregate, overall score and evidence codec), so that an upgraded or edited plug-in rescores
    instead of reusing its old numbers (olv2bench's own code is covered by its version; boards of the built-in
    tasks get no field, so that their keys stay as they were)."""
    spec = manifest.spec
    codec = spec.evidence_codec
    parts = (spec.evidence_fn, spec.aggregate_fn, spec.aggregate_protocols, spec.overall_score,
             None if codec is None else codec.encode, None if codec is None else codec.decode)
    names = sorted({m for m in (getattr(_unwrapped(f), "__module__", None) for f in parts if f is not None)
                    if isinstance(m, str) and m.split(".")[0] != __name__.split(".")[0]})
    if not names:
        return {}
    digests = {}
    for name in names:
        path = getattr(sys.modules.get(name), "__file__", None)
        try:
            with open(path, "rb") as fh:  # type: ignore[arg-type]
                digests[name] = hashlib.sha256(fh.read()).hexdigest()
        except (OSError, TypeError):  # no file (built in memory): a key no later run shares, so never reused
            digests[name] = os.urandom(16).hex()
    return {"task_code_sha256": digests}


def _unwrapped(fn: Any) -> Any:
    """The function a plug-in's callable runs: through ``functools.partial`` and ``functools.wraps`` layers
    (a partial's own module is ``functools``, which would hash the standard library instead of the plug-in)."""
    for _ in range(100):  # a cycle of wrappers ends here
        inner = getattr(fn, "func", None) if isinstance(fn, functools.partial) else getattr(fn, "__wrapped__", None)
        if inner is None:
            return fn
        fn = inner
    return fn


def _selection_fields(manifest: Manifest) -> Dict[str, str]:
    """The cache key's digests of the manifest's frame list and group map, where it names them (else nothing,
    so that the keys of boards without them stay as they were)."""
    out = {}
    if manifest.frames is not None:
        out["frames_sha256"] = _file_digest(manifest.frames, manifest.folder)
    if manifest.groups is not None:
        out["groups_sha256"] = _file_digest(manifest.groups, manifest.folder)
    return out


def _has_breakdowns(manifest: Manifest) -> bool:
    """Whether the board shows breakdowns (close/far, intersection, segment): its manifest's ``breakdowns``."""
    return manifest.breakdowns


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _check_payload(payload: Mapping[str, Any], manifest: Manifest) -> None:
    """Raise CacheError unless ``payload`` has every number the report reads, finite where it must be."""
    try:
        for p in manifest.protocols:
            r = payload["results"][p.value]
            bd = payload["breakdown"][p.value]
            found = r.get("task", DEFAULT_TASK)  # Result.to_dict names the task where not the default one
            if found != manifest.spec.name:
                raise CacheError(f"scored for the {found} task")
            for m in manifest.metrics:
                if not _is_number(r[m]) or not math.isfinite(r[m]):
                    raise CacheError(f"bad value of {m}")
            parts = FRAME_PARTS["close_far"] if _has_breakdowns(manifest) else ()
            if not _has_breakdowns(manifest) and bd:
                raise CacheError("breakdowns where the board has none")
            for part in set(parts) | set(bd):
                row = bd[part]
                if set(row) != set(manifest.metrics) | {k for k, _ in manifest.spec.breakdown_counts} | {"kind"}:
                    raise CacheError("bad breakdown record")
                if not isinstance(row["kind"], str):
                    raise CacheError("bad breakdown kind")
                for k, _ in manifest.spec.breakdown_counts:
                    if not isinstance(row[k], int) or isinstance(row[k], bool):
                        raise CacheError("bad breakdown count")
                for m in manifest.metrics:
                    if not _is_number(row[m]):
                        raise CacheError(f"bad breakdown value of {m}")
            if not all(isinstance(r[k], dict) for k in _detail_keys(manifest)):
                raise CacheError("bad result record")
    except (KeyError, TypeError) as exc:
        raise CacheError(f"incomplete payload ({type(exc).__name__})") from None


def _detail_keys(manifest: Manifest) -> Tuple[str, ...]:
    """The result details the report carries: APs per threshold (and per area category), counts, ties."""
    areas = ("area_ap",) if manifest.spec.areas else ()
    return ("lane_ap",) + areas + ("attribute_ap", "counts", "ties")


def _read_predictions(path: str, folder: str, task: str):
    """The predictions of ``path``, refused unless they are of the board's ``task``."""
    try:
        pred = open_predictions(path)
    except OSError as exc:
        raise InputError(f"cannot read ({exc.strerror or type(exc).__name__})", source=_display(path, folder)) from None
    if not pred.is_of(task):
        _check_task(pred.task, task, path, folder)
    return pred


def _check_entry_tasks(manifest: Manifest) -> None:
    """Refuse, before any is scored, the first submission that is not of the board's task.

    Each file's task is read from as little of it as its format allows
    (:func:`~olv2bench.io.predictions_task`), and from the whole file where
    that finds another task.
    """
    for entry in manifest.entries:
        try:
            found = predictions_task(entry.predictions, expected=manifest.spec.name)
        except OSError as exc:
            raise InputError(f"cannot read ({exc.strerror or type(exc).__name__})",
                             source=_display(entry.predictions, manifest.folder)) from None
        _check_task(found, manifest.spec.name, entry.predictions, manifest.folder)


def _check_task(found: str, task: str, path: str, folder: str) -> None:
    if found != task:
        raise InputError(f"the frames are of the {found} task, but the manifest's task is {task} "
                         f"(its \"task\" key; default {DEFAULT_TASK})", source=_display(path, folder))


def _score_entry(gt, entry, manifest: Manifest, cache_dir: Optional[str], gt_digest: str,
                 log: Callable[[str], object]) -> Dict[str, Any]:
    protos = manifest.protocols
    folder = manifest.folder
    fields = cache_fields(manifest, _file_digest(entry.predictions, folder), gt_digest)
    if cache_dir:
        try:
            hit = read_entry(cache_dir, fields, list(gt.frames))
            if hit is not None:
                _check_payload(hit[1], manifest)
        except CacheError as exc:
            warnings.warn(f"cache entry of {quote(entry.name)} is {exc}; scoring it again", OLV2BenchWarning,
                          stacklevel=2)
            hit = None
        if hit is not None:
            evidence, payload = hit
            return {"evidence": evidence, "results": payload["results"], "breakdown": payload["breakdown"],
                    "cached": True}
    log(f"scoring {quote(entry.name)}")
    pred = _read_predictions(entry.predictions, folder, manifest.spec.name)
    config = EvalConfig(protocol=protos[0], tie_order=manifest.tie_order)
    task = manifest.spec.name
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OLV2BenchWarning)
        # Close/far, intersection (where the GT carries its flags) and every segment, where the task has them.
        parts = (Breakdowns(close_far=True, segment=True, close_far_x_m=manifest.close_far_x_m,
                            intersection="intersection" in manifest.spec.breakdown_kinds and has_intersection_flags(gt))
                 if _has_breakdowns(manifest) else Breakdowns())
        # A board with a frame list scores each submission on the listed frames (a submission covers its split).
        pairs = pair_frames(gt, pred, gt_frames_only=manifest.frames is not None)
        evidence = evidence_for_pairs(list(pairs), config, protos, breakdowns=parts, task=task)
        breakdown: Dict[str, Dict[str, Any]] = {p.value: {} for p in protos}
        results = {}
        for p in protos:
            r = result_from_evidence(evidence, EvalConfig(protocol=p, tie_order=manifest.tie_order), pred.metadata,
                                     breakdowns=parts, task=task)
            results[p.value] = r.to_dict()
            results[p.value].pop("breakdowns", None)
            for part, sub in r.breakdowns.items():
                breakdown[p.value][part] = BreakdownRow(
                    metrics={m: sub[m] for m in manifest.metrics},
                    counts={k: sub.counts[k] for k, _ in manifest.spec.breakdown_counts},
                    kind=r.breakdown_kinds[part]).to_dict()
    if cache_dir:
        try:
            write_entry(cache_dir, fields, evidence, {"entry": entry.name, "results": results, "breakdown": breakdown})
        except (OSError, InputError) as exc:  # the cache only saves time: go on without it
            why = exc.strerror if isinstance(exc, OSError) else exc.message
            warnings.warn(f"could not write the cache entry of {quote(entry.name)} "
                          f"({why or type(exc).__name__}); its scores are not cached", OLV2BenchWarning, stacklevel=2)
    return {"evidence": evidence, "results": results, "breakdown": breakdown, "cached": False}


def _rel(value: float, base: float) -> Optional[float]:
    return None if base == 0 else value / base - 1.0


def _score_check(row, manifest: Manifest) -> Dict[str, Any]:
    """Is the printed overall score (OLS or OLUS) what its printed parts give, within their rounding?"""
    m = row.metrics
    half = 0.5e-4  # printed to 4 decimals
    spec = manifest.spec
    *names, score = manifest.metrics
    lo = spec.overall({k: max(m[k] - half, 0.0) for k in names})  # the score rises with every part
    hi = spec.overall({k: m[k] + half for k in names})
    computed = spec.overall({k: m[k] for k in names})
    return {"computed": computed, "consistent": bool(lo - half <= m[score] <= hi + half)}


def build_report(manifest: Manifest, gt, scored: Dict[str, Dict[str, Any]], resamples: int, seed: int,
                 groups: Optional[GroupMap] = None) -> Dict[str, Any]:
    """Everything the outputs show, as plain JSON-ready data (with a table per group where ``groups`` is given)."""
    protos = [p.value for p in manifest.protocols]
    metrics = manifest.metrics
    tokens = list(gt.frames)
    segments = sorted({t[1] for t in tokens})
    boot_warn = []
    if len(segments) < MIN_SEGMENTS:
        boot_warn.append(
            f"only {len(segments)} segment(s): segment-level intervals rest on {len(segments)} scene(s) and mean "
            f"little; frames within a scene are not independent, so frame-level intervals are too narrow"
        )
    samples: Dict[str, Dict[str, Dict[str, np.ndarray]]] = {}
    seg_samples: Dict[str, Dict[str, Dict[str, np.ndarray]]] = {}
    if resamples:
        Wf = bs.frame_weights(len(tokens), resamples, np.random.default_rng(seed))
        Ws = bs.segment_weights([t[1] for t in tokens], resamples, np.random.default_rng(seed + 1))
        for name, data in scored.items():
            resample = bs.resampler(data["evidence"], manifest.spec, manifest.tie_order)
            samples[name] = {p.value: v for p, v in resample(Wf, manifest.protocols).items()}
            seg_samples[name] = {p.value: v for p, v in resample(Ws, manifest.protocols).items()}
    base = manifest.baseline
    entries = []
    for e in manifest.entries:
        data = scored[e.name]
        item = EntryRow(
            name=e.name, base_model=e.base_model, training=e.training, fusion=e.fusion,
            trainable_params=format_params(e.trainable_params), trainable_params_count=e.trainable_params,
            lambda_=e.lambda_, notes=e.notes,
            predictions=_display(e.predictions, manifest.folder), baseline=e.name == base,
            results={}, breakdown=data["breakdown"],
        )
        for p in protos:
            r = data["results"][p]
            res = {m: r[m] for m in metrics}
            block: Dict[str, Any] = {"metrics": res}
            block.update({k: r[k] for k in _detail_keys(manifest)})
            if resamples:
                block["ci"] = {m: stable_interval(bs.interval(samples[e.name][p][m])) for m in metrics}
                block["ci_segments"] = {m: stable_interval(bs.interval(seg_samples[e.name][p][m])) for m in metrics}
            if e.name != base:
                b = scored[base]["results"][p]
                delta = {}
                for m in metrics:
                    d: Dict[str, Any] = {"abs": res[m] - b[m], "rel": _rel(res[m], b[m])}
                    if resamples:
                        diff = samples[e.name][p][m] - samples[base][p][m]
                        sdiff = seg_samples[e.name][p][m] - seg_samples[base][p][m]
                        d["ci"] = stable_interval(bs.interval(diff))
                        d["significant"] = bool(d["ci"][0] > 0 or d["ci"][1] < 0)
                        d["ci_segments"] = stable_interval(bs.interval(sdiff))
                        d["significant_segments"] = bool(d["ci_segments"][0] > 0 or d["ci_segments"][1] < 0)
                    delta[m] = d
                block["delta"] = delta
            item.results[p] = block
        entries.append(item.to_dict())
    published = []
    pub_base = next((r for r in manifest.published if r.name == manifest.published_baseline), None)
    for r in manifest.published:
        published.append(PublishedRow(
            name=r.name, trainable_params=format_params(r.trainable_params),
            trainable_params_count=r.trainable_params, lambda_=r.lambda_, notes=r.notes,
            metrics=dict(r.metrics), baseline=r.name == manifest.published_baseline,
            score_check=_score_check(r, manifest),
            relative={m: (_rel(r.metrics[m], pub_base.metrics[m]) if pub_base and r is not pub_base else None)
                      for m in metrics},
        ).to_dict())
    out = {
        "title": manifest.title,
        "note": manifest.note,
        "synthetic": manifest.synthetic,
        "task": manifest.spec.name,
        "metrics": list(metrics),
        "breakdowns": _has_breakdowns(manifest),
        "olv2bench_version": __version__,
        "ground_truth": {"path": _display(manifest.ground_truth, manifest.folder), "frames": len(tokens),
                         "segments": len(segments)},
        "protocols": protos,
        "baseline": base,
        "bootstrap": {"resamples": resamples, "seed": seed, "level": 0.95, "paired": True,
                      "segments": len(segments), "min_segments": MIN_SEGMENTS,
                      "segment_marks": len(segments) >= MIN_SEGMENTS, "warnings": boot_warn},
        "close_far_x_m": manifest.close_far_x_m,
        "entries": entries,
        "published": {"source": manifest.published_source, "protocol": manifest.published_protocol,
                      "baseline": manifest.published_baseline, "rows": published},
    }
    if groups is not None:
        out["groups"] = group_tables(manifest, gt, scored, resamples, seed, groups)
    return out


def group_tables(manifest: Manifest, gt, scored: Dict[str, Dict[str, Any]], resamples: int, seed: int,
                 groups: GroupMap) -> Dict[str, Any]:
    """Every entry's numbers on each group of frames, as if the group were the whole set, with bootstrap
    intervals over the group's segments (whole segments resampled: a city of few segments gets wide ones).

    The groups are in order of their first frame; frames without a label form one more group,
    :data:`~olv2bench.constants.UNGROUPED_PART`.
    """
    labels = group_labels(gt, groups)
    tokens = list(gt.frames)
    members: Dict[str, List[int]] = {}
    rest: List[int] = []
    for i, t in enumerate(tokens):
        label = labels[t]
        (rest if label is None else members.setdefault(label, [])).append(i)
    if rest:
        members[UNGROUPED_PART] = rest
    parts = []
    for k, (label, idx) in enumerate(members.items()):
        segments = ["/".join(tokens[i][:2]) for i in idx]
        W = (bs.segment_weights(segments, resamples, np.random.default_rng(seed + 2 + k)) if resamples else None)
        entries: Dict[str, Dict[str, Any]] = {}
        for e in manifest.entries:
            evidence = [scored[e.name]["evidence"][i] for i in idx]
            samples = (bs.resampler(evidence, manifest.spec, manifest.tie_order)(W, manifest.protocols)
                       if W is not None else None)
            per: Dict[str, Any] = {}
            for p in manifest.protocols:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", OLV2BenchWarning)
                    r = result_from_evidence(evidence, EvalConfig(protocol=p, tie_order=manifest.tie_order),
                                             task=manifest.spec.name)
                block: Dict[str, Any] = {"metrics": {m: r[m] for m in manifest.metrics}}
                if samples is not None:
                    block["ci_segments"] = {m: bs.interval(samples[p][m]) for m in manifest.metrics}
                per[p.value] = block
            entries[e.name] = per
        n_segments = len(set(segments))
        parts.append({"label": label, "frames": len(idx), "segments": n_segments,
                      "few_segments": n_segments < MIN_SEGMENTS, "entries": entries})
    return {"source": _display(manifest.groups or groups.source, manifest.folder), "unlabelled_frames": len(rest),
            "parts": parts}


def run_leaderboard(folder, bootstrap: Optional[int] = None, seed: Optional[int] = None, use_cache: bool = True,
                    log: Callable[[str], object] = lambda line: None,
                    warn: Optional[Callable[[str], object]] = None) -> str:
    """Score, bootstrap and render; returns a one-paragraph summary.

    ``log`` is told each entry as it is scored. The run's warnings (intervals on few segments, the chart
    left out without matplotlib) go to ``warn`` where given, else into the summary as ``warning:`` lines.

    Raises
    ------
    InputError
        A bad manifest or input file, a path out of the folder, an output that cannot be written
        (missing folder, disk full, permission denied), or more resamples than the bounds allow
        (:func:`olv2bench.bounds.check_resamples`).
    """
    manifest = load_manifest(folder)
    resamples = manifest.resamples if bootstrap is None else bootstrap
    seed = manifest.seed if seed is None else seed
    if resamples < 0:
        raise InputError(f"{{option}} must not be negative, got {resamples}", option="bootstrap")
    if seed < 0:
        raise InputError(f"{{option}} must not be negative, got {seed}", option="seed")
    # The count's own bound before the GT is read, the resampled frames' after; either message names where
    # the count came from (the manifest's field, or the option).
    where: Dict[str, Any] = (dict(source=_display(manifest.path, manifest.folder), field="bootstrap.resamples")
                             if bootstrap is None else dict(option="bootstrap"))
    check_resamples(resamples, 0, **where)
    # The digest walks the GT (a JSON tree's every file) and refuses a link out of the folder before
    # anything is read from it: what lies outside is neither read nor told apart from what does not exist.
    gt_digest = _file_digest(manifest.ground_truth, manifest.folder)
    try:
        # A JSON tree may hold both tasks' files: the manifest's task chooses; a file is read as it is.
        tree_task = manifest.spec.name if os.path.isdir(manifest.ground_truth) else None
        frames = None if manifest.frames is None else as_frame_list(manifest.frames)
        gt = open_ground_truth(manifest.ground_truth, split=manifest.split, point_interval=manifest.point_interval,
                               task=tree_task, frames=frames)
        groups = None if manifest.groups is None else as_group_map(manifest.groups)
    except OSError as exc:
        raise InputError(f"cannot read ({exc.strerror or type(exc).__name__})",
                         source=_display(manifest.ground_truth, manifest.folder)) from None
    gt.check_not_empty(_display(manifest.ground_truth, manifest.folder))
    _check_task(gt.task, manifest.spec.name, manifest.ground_truth, manifest.folder)
    check_resamples(resamples, len(gt.frames), **where)
    _check_entry_tasks(manifest)
    cache_dir = os.path.join(manifest.folder, ".cache") if use_cache else None
    if cache_dir and os.path.lexists(cache_dir) and (os.path.islink(cache_dir) or not os.path.isdir(cache_dir)):
        warnings.warn(".cache is not a folder of the leaderboard folder (a link or a file); scoring without the cache",
                      OLV2BenchWarning, stacklevel=2)
        cache_dir = None
    if cache_dir and manifest.spec.evidence_codec is None:
        warnings.warn(f"the {manifest.spec.name} task has no evidence codec (TaskSpec.evidence_codec): scoring without "
                      "the cache", OLV2BenchWarning, stacklevel=2)
        cache_dir = None
    scored = {e.name: _score_entry(gt, e, manifest, cache_dir, gt_digest, log) for e in manifest.entries}
    report = build_report(manifest, gt, scored, resamples, seed, groups)
    had_png = os.path.lexists(os.path.join(manifest.folder, PNG_NAME))
    written = write_outputs(report, manifest.folder)
    fresh = sum(not d["cached"] for d in scored.values())
    lines = [f"{len(manifest.entries)} scored entries ({fresh} scored now, {len(scored) - fresh} from cache), "
             f"{len(manifest.published)} published rows; protocols {', '.join(report['protocols'])}; "
             f"{resamples} paired bootstrap resamples"]
    notes = list(report["bootstrap"]["warnings"])
    if report.get("groups", {}).get("unlabelled_frames"):
        notes.append(f"{report['groups']['unlabelled_frames']} frame(s) have no group in "
                     f"{report['groups']['source']}; shown together as {UNGROUPED_PART!r}")
    skipped = []
    if not any(os.path.basename(p) == PNG_NAME for p in written):
        skipped.append(f"skipped the chart {PNG_NAME}: it needs matplotlib (olv2bench's [plot] extra: pip install "
                       "matplotlib)" + (f"; removed the {PNG_NAME} of an earlier run, which no longer matched the "
                                        "numbers" if had_png else ""))
    if warn is not None:
        for w in notes + skipped:
            warn(w)
        notes, skipped = [], []
    lines += [f"warning: {w}" for w in notes]
    lines.append("wrote " + ", ".join(_display(p, manifest.folder) for p in written))
    lines += [f"warning: {w}" for w in skipped]
    return "\n".join(lines)
