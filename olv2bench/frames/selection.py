"""Which frames to score (a frame list) and how to group them (a group map), as data.

A :class:`FrameList` is an ordered list of tokens ``(split, segment_id,
timestamp)``: SMERF's ``data_dict_subset_A_{train,val}_disjoint.txt``, a JSON
list of triples, or the kit's data dict ``{split: {segment_id: [timestamps]}}``
(:func:`frame_list_of` builds one from Python values,
:func:`olv2bench.io.groups.read_frame_list` from a file).
:func:`select_frames` cuts ground truth to it, in the list's order, which is
the order of the collection SMERF builds from such a list.

A :class:`GroupMap` gives frames a label (a city) by their segment id or by
the log they come from (``meta_data.source_id``): SMERF's
``data/ArgoverseV2/{train,val,test}_city.pkl`` maps Argoverse 2 log ids to
city codes. :func:`group_labels` labels every frame of a ground truth.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any, Callable, Container, Dict, List, Mapping, Optional, Sequence, Tuple

from ..constants import MAX_TOKEN_CHARS, UNGROUPED_PART
from ..errors import InputError, clip, quote
from .dataset import GroundTruth
from .frame import Token, as_token

__all__ = ["FrameList", "GroupMap", "frame_list_of", "group_map_of", "select_frames", "group_labels",
           "tokens_of_data_dict", "checked_tokens", "check_listed", "MAX_SHOWN"]

#: Frames a message names at most.
MAX_SHOWN = 3


def _digest(value: Any) -> str:
    text = json.dumps(value, separators=(",", ":"), sort_keys=True, ensure_ascii=False)
    return hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()


@dataclasses.dataclass(frozen=True)
class FrameList:
    """An ordered list of frames to score.

    Attributes
    ----------
    tokens : tuple of token
        ``(split, segment_id, timestamp)``, each once, in the list's order.
    source : str
        Where the list came from (a path, or ``"frames"`` for Python values).
    sha256 : str
        SHA-256 (hex) of the file's bytes; of a canonical JSON of the tokens
        for a list given as Python values. Results record it.
    """

    tokens: Tuple[Token, ...]
    source: str = "frames"
    sha256: str = ""

    def __len__(self) -> int:
        return len(self.tokens)

    @property
    def splits(self) -> Tuple[str, ...]:
        """The splits the list names, in order of first appearance."""
        return tuple(dict.fromkeys(t[0] for t in self.tokens))


@dataclasses.dataclass(frozen=True)
class GroupMap:
    """Labels (such as city codes) of segment ids or of source log ids.

    Attributes
    ----------
    labels : dict of str to str
        Segment id or ``meta_data.source_id`` to label.
    source : str
    sha256 : str
        SHA-256 (hex) of the file's bytes (of a canonical JSON of ``labels``
        for a map given as a dict). Results record it.
    """

    labels: Mapping[str, str]
    source: str = "groups"
    sha256: str = ""

    def label(self, segment_id: str, source_id: Optional[str]) -> Optional[str]:
        """The label of a frame: its segment id's, else its log's, else None."""
        found = self.labels.get(segment_id)
        if found is None and source_id is not None:
            found = self.labels.get(source_id)
        return found


def tokens_of_data_dict(data: Mapping[Any, Any], source: str) -> List[Tuple[Any, Any, Any]]:
    """The triples of the kit's data dict ``{split: {segment_id: [timestamps]}}`` in its order.

    A timestamp may carry the ``.json`` of the frame file's name, as in
    ``data_dict_subset_A.json``; it is dropped.

    Raises
    ------
    InputError
        A level that is not a dict (a list of timestamps at the last).
    """
    out: List[Tuple[Any, Any, Any]] = []
    for split, segments in data.items():
        if not isinstance(segments, Mapping):
            raise InputError(f"split {quote(split, 40)} is not an object of segment ids", source=source)
        for segment, stamps in segments.items():
            if not isinstance(stamps, (list, tuple)):
                raise InputError(f"segment {quote(segment, 60)} of split {quote(split, 40)} is not a list of "
                                 "timestamps", source=source)
            for ts in stamps:
                if isinstance(ts, str) and ts.endswith(".json"):
                    ts = ts[: -len(".json")]
                out.append((split, segment, ts))
    return out


def checked_tokens(triples: Sequence[Any], source: str, where: Callable[[int], str]) -> Tuple[Token, ...]:
    """The triples as tokens, each once; ``where(i)`` names entry ``i`` in messages (``line 3``).

    Raises
    ------
    InputError
        A malformed triple, a frame listed twice, or none at all.
    """
    seen: Dict[Token, int] = {}
    for i, raw in enumerate(triples):
        if type(raw) is tuple and len(raw) == 3 and all(
                type(t) is str and t and len(t) <= MAX_TOKEN_CHARS and t.strip() == t for t in raw):
            token: Token = raw  # the common case, checked as the slow path below checks it
        else:
            try:
                token = as_token(raw)
            except InputError as err:
                raise InputError(f"{where(i)}: {err.message}", source=source) from None
            if any(not t or t.strip() != t for t in token):
                raise InputError(f"{where(i)}: a token part is empty or has surrounding spaces", source=source)
        if token in seen:
            raise InputError(f"{where(i)}: frame {clip('/'.join(token), 60)} is listed twice (first at "
                             f"{where(seen[token])})", source=source)
        seen[token] = i
    if not seen:
        raise InputError("the frame list names no frame", source=source)
    return tuple(seen)


def frame_list_of(value: Any, source: str = "frames") -> FrameList:
    """A :class:`FrameList` of a FrameList, a sequence of ``(split, segment_id, timestamp)`` or a data dict.

    Raises
    ------
    InputError
        A malformed entry, a frame listed twice, or no frame.
    """
    if isinstance(value, FrameList):
        return value
    if isinstance(value, Mapping):
        triples: Sequence[Any] = tokens_of_data_dict(value, source)
        kind = "frame"
    elif isinstance(value, (list, tuple)):
        triples, kind = value, "entry"
    else:
        raise InputError(f"expected a list of (split, segment_id, timestamp) or a data dict "
                         f"{{split: {{segment_id: [timestamps]}}}}, got {type(value).__name__}", source=source)
    tokens = checked_tokens(triples, source, lambda i: f"{kind} {i + 1}")
    return FrameList(tokens=tokens, source=source, sha256=_digest([list(t) for t in tokens]))


def group_map_of(value: Any, source: str = "groups") -> GroupMap:
    """A :class:`GroupMap` of a GroupMap or a dict from segment id or log id to label.

    Raises
    ------
    InputError
        Not a dict, a key or label that is not a non-empty string, or the
        label :data:`~olv2bench.constants.UNGROUPED_PART`.
    """
    if isinstance(value, GroupMap):
        return value
    if not isinstance(value, Mapping):
        raise InputError(f"expected a dict from segment id or log id to label, got {type(value).__name__}",
                         source=source)
    labels: Dict[str, str] = {}
    for key, label in value.items():
        if not isinstance(key, str) or not key:
            raise InputError(f"a key is not a segment id or log id (text): {quote(key, 60)}", source=source)
        if not isinstance(label, str) or not label.strip():
            raise InputError(f"the label of {quote(key, 60)} is not a non-empty text: {quote(label, 60)}",
                             source=source)
        labels[key] = label.strip()
        if labels[key] == UNGROUPED_PART:
            raise InputError(f"the label {UNGROUPED_PART!r} (of {quote(key, 60)}) names the frames without a label; "
                             "rename it", source=source)
    if not labels:
        raise InputError("the group map labels nothing", source=source)
    return GroupMap(labels=labels, source=source, sha256=_digest(labels))


def select_frames(gt: GroundTruth, frames: FrameList) -> GroundTruth:
    """``gt`` cut to the listed frames, in the list's order (recording the list's SHA-256).

    Raises
    ------
    InputError
        Listed frames the ground truth does not hold (naming the first few).
    """
    check_listed(frames, gt.frames, gt.source)
    kept = {t: gt.frames[t] for t in frames.tokens}
    meta = {t: gt.meta[t] for t in frames.tokens if t in gt.meta}
    return dataclasses.replace(gt, frames=kept, meta=meta, frames_sha256=frames.sha256)


def check_listed(frames: FrameList, held: Container[Token], gt_source: str) -> None:
    """Refuse a frame list naming frames that the ground truth (``held``, read from ``gt_source``) lacks.

    Raises
    ------
    InputError
        Naming how many are missing and the first few.
    """
    missing = [t for t in frames.tokens if t not in held]
    if missing:
        raise InputError(
            f"{len(missing)} of {len(frames)} listed frame(s) are not in the ground truth ({clip(gt_source)}), "
            "e.g. " + ", ".join(clip("/".join(t), 60) for t in missing[:MAX_SHOWN]),
            source=frames.source,
        )


def group_labels(gt: GroundTruth, groups: GroupMap) -> Dict[Token, Optional[str]]:
    """Every frame's label (by segment id, else by ``meta_data.source_id``), None where the map has none."""
    out: Dict[Token, Optional[str]] = {}
    for token in gt.frames:
        meta = gt.meta.get(token)
        out[token] = groups.label(token[1], None if meta is None else meta.source_id)
    return out
