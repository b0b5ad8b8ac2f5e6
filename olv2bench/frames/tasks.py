"""What each task's frames are: the frame-level half of the task registry (:mod:`olv2bench.tasks`).

A :class:`FrameSpec` says which list identifies a task's per-frame dict and
which functions validate its GT and predicted frames; :func:`detect_task`
reads the task off a collection. The readers and :mod:`.dataset` use these;
how frames become metrics is :class:`olv2bench.tasks.TaskSpec`'s part (a
``TaskSpec`` is a ``FrameSpec``: :func:`olv2bench.tasks.register_task` files
a task here too, so that the readers, below the metrics, know it).

This module and :mod:`olv2bench.tasks` are the only places that name the
built-in tasks. Tasks of other packages are found through the entry-point
group :data:`ENTRY_POINT_GROUP` the first time a name or a frame dict is of
no registered task (:func:`load_plugins`).
"""

from __future__ import annotations

import dataclasses
import importlib
import re
import sys
import warnings
from typing import Any, Callable, Dict, Mapping, Optional, Tuple, Union

from ..constants import Task
from ..errors import InputError, OLV2BenchWarning, clip
from . import frame as _centerline
from . import lanesegment as _lanesegment
from .frame import Token
from .rules import RANGE_RULES, count_raw_lanes, lane_out_of_range, no_range_rule

__all__ = ["FrameSpec", "FRAME_SPECS", "ENTRY_POINT_GROUP", "frame_spec", "whole_spec", "detect_task", "as_task",
           "register_frame_spec", "unregister_frame_spec", "load_plugins", "spec_of_frame", "claimant", "DEFAULT_TASK"]

#: The entry-point group under which other packages name their tasks (a :class:`olv2bench.tasks.TaskSpec`,
#: or a callable that registers one).
ENTRY_POINT_GROUP = "olv2bench.tasks"


@dataclasses.dataclass(frozen=True)
class FrameSpec:
    """What a task's frames are.

    Attributes
    ----------
    task : Task or str
        The task's name (a :class:`~olv2bench.constants.Task` for the built-in tasks, a plain string for others).
    frame_key : str
        The list that identifies a per-frame dict of this task (``lane_centerline`` / ``lane_segment``).
    gt_frame, pred_frame : callable ``(token, dict) -> frame``
        Validate the official ``annotation`` / ``predictions`` dict of one frame.
    empty_pred_frame : callable ``(token) -> frame``
        The frame scored for a missing prediction.
    frame_types : tuple of type
        The frame classes of the task.
    claims : callable ``(dict) -> bool``, optional
        Whether a per-frame dict is of this task (default: it has :attr:`frame_key`).
    out_of_range : callable ``(frame) -> RangeCounts``, optional
        The frame's values outside the documented ranges
        (:func:`~olv2bench.frames.rules.count_out_of_range`); None: no value is out of range.
    raw_lanes : callable ``(frame) -> int``, optional
        GT lanes still of the info files' raw point count (:func:`~olv2bench.frames.rules.count_raw_lanes`);
        None: the task has no such rule.
    title : str
        The task's name in messages (default: :attr:`name`; ``"lane-segment"``).
    point_interval : bool
        Whether GT lanes given as dicts may be subsampled (``point_interval=``).
    """

    task: Union[Task, str]
    frame_key: str
    gt_frame: Callable[[Any, Any], Any]
    pred_frame: Callable[[Any, Any], Any]
    empty_pred_frame: Callable[[Token], Any]
    frame_types: Tuple[type, ...]
    claims: Optional[Callable[[Mapping[str, Any]], bool]] = None
    out_of_range: Optional[Callable[[Any], Any]] = None
    raw_lanes: Optional[Callable[[Any], int]] = None
    title: str = ""
    point_interval: bool = False

    @property
    def name(self) -> str:
        """The task's name, a plain string (``"centerline"``, ``"lanesegment"``, or a plug-in's)."""
        return self.task.value if isinstance(self.task, Task) else str(self.task)

    @property
    def display(self) -> str:
        """The task's name in messages (:attr:`title`, else :attr:`name`)."""
        return self.title or self.name

    def is_of(self, data: Mapping[str, Any]) -> bool:
        """Whether a per-frame dict is of this task (:attr:`claims`, else it has :attr:`frame_key`).

        A ``claims`` that raises on a dict (a stranger's dict, another task's) does not claim it: the
        dict is then validated as the task that does claim it, or the default one, says.
        """
        if self.claims is None:
            return self.frame_key in data
        try:
            return bool(self.claims(data))
        except Exception:  # a plug-in's check, on a dict it never expected
            return False


class _ByName(Dict[str, FrameSpec]):
    """A dict keyed by task name that also takes a :class:`~olv2bench.constants.Task` (whose hash is not its name's)."""

    def __getitem__(self, key: Any) -> FrameSpec:
        return super().__getitem__(key.value if isinstance(key, Task) else key)

    def __contains__(self, key: Any) -> bool:
        return super().__contains__(key.value if isinstance(key, Task) else key)

    def get(self, key: Any, default: Any = None) -> Any:
        return super().get(key.value if isinstance(key, Task) else key, default)


#: Every registered task's frame half, by name (a :class:`~olv2bench.constants.Task` works too); the built-in
#: tasks first.
FRAME_SPECS: Dict[str, FrameSpec] = _ByName({
    Task.CENTERLINE.value: FrameSpec(
        task=Task.CENTERLINE,
        frame_key="lane_centerline",
        gt_frame=_centerline.gt_frame,
        pred_frame=_centerline.pred_frame,
        empty_pred_frame=_centerline.empty_pred_frame,
        frame_types=(_centerline.Frame,),
        out_of_range=lane_out_of_range,
        raw_lanes=count_raw_lanes,
        point_interval=True,
    ),
    Task.LANESEGMENT.value: FrameSpec(
        task=Task.LANESEGMENT,
        frame_key="lane_segment",
        gt_frame=_lanesegment.ls_gt_frame,
        pred_frame=_lanesegment.ls_pred_frame,
        empty_pred_frame=_lanesegment.ls_empty_pred_frame,
        frame_types=(_lanesegment.LaneSegmentFrame,),
        claims=_lanesegment.is_lanesegment_dict,
        title="lane-segment",
        out_of_range=lane_out_of_range,
        raw_lanes=count_raw_lanes,
    ),
})
#: The task of a collection whose first frame no task claims (and of an empty one).
DEFAULT_TASK: str = Task.CENTERLINE.value

_PLUGINS_LOADED = [False]
#: The module that files the built-in tasks' whole specs over the frame halves filed here.
_BUILTIN_TASKS = "olv2bench.tasks"
#: A task's name: one short word (messages, tables, JSON and ``--task`` show it).
_TASK_NAME_CHARS = 40
_TASK_NAME = re.compile(rf"[A-Za-z][A-Za-z0-9_.-]{{0,{_TASK_NAME_CHARS - 1}}}")


def register_frame_spec(spec: FrameSpec, replace: bool = False) -> FrameSpec:
    """File a task's frame half (:func:`olv2bench.tasks.register_task` does it for a whole task).

    Raises
    ------
    ValueError
        Its name is not one short word (a letter, then letters, digits, ``_``, ``-``, ``.``), a task of that
        name is registered (and ``replace`` is false), or its frame key is another task's.
    """
    name = spec.name
    if not isinstance(name, str) or not _TASK_NAME.fullmatch(name):
        raise ValueError(f"a task's name is a letter then at most {_TASK_NAME_CHARS - 1} letters, digits, '_', '-' "
                         f"or '.' (it is shown in messages and tables), got {clip(repr(spec.task), 60)}")
    if name in FRAME_SPECS and not replace:
        raise ValueError(f"a task named {name!r} is already registered")
    for other in FRAME_SPECS.values():
        if other.name != name and other.frame_key == spec.frame_key:
            raise ValueError(f"task {name!r}: its frame key {spec.frame_key!r} is task {other.name!r}'s")
    FRAME_SPECS[name] = spec
    _file_rules(spec)
    return spec


def _file_rules(spec: FrameSpec) -> None:
    for cls in spec.frame_types:
        RANGE_RULES[cls] = spec.out_of_range or no_range_rule


def unregister_frame_spec(name: str) -> None:
    """Forget a task filed by :func:`register_frame_spec` (its frame classes' rules too, unless another task
    registered has the class: its rule is filed again)."""
    spec = FRAME_SPECS.pop(name)
    for cls in spec.frame_types:
        RANGE_RULES.pop(cls, None)
    for other in FRAME_SPECS.values():
        if set(other.frame_types) & set(spec.frame_types):
            _file_rules(other)


def load_plugins() -> None:
    """Register the tasks other installed packages name under :data:`ENTRY_POINT_GROUP` (once).

    An entry point is a :class:`~olv2bench.tasks.TaskSpec` (registered here)
    or a callable that registers its tasks itself. One that cannot be loaded,
    is neither, or names a task already registered (a built-in one, or
    another package's) is warned about (:class:`~olv2bench.errors.OLV2BenchWarning`)
    and left out: the other tasks still work.
    """
    if _PLUGINS_LOADED[0]:
        return
    _PLUGINS_LOADED[0] = True
    try:
        from importlib import metadata
    except ImportError:  # pragma: no cover (Python < 3.8)
        return
    try:
        found = metadata.entry_points()
        points = list(found.select(group=ENTRY_POINT_GROUP) if hasattr(found, "select")
                      else found.get(ENTRY_POINT_GROUP, ()))  # Python 3.8, 3.9
    except Exception as exc:  # an installed distribution's unreadable metadata
        _plugin_warning("the installed packages' entry points could not be read", exc)
        return
    for point in points:
        try:
            _load_plugin(point)
        except (Exception, SystemExit) as exc:  # another package's bug: said once, and the other tasks still work
            _plugin_warning(f"the task plug-in {clip(getattr(point, 'name', '?'), 60)!r} "
                            f"({clip(getattr(point, 'value', '?'), 100)}) could not be loaded", exc)


def _load_plugin(point: Any) -> None:
    """Register one entry point's task (see :func:`load_plugins`); raise for one that is not a task."""
    obj = point.load()
    if isinstance(obj, FrameSpec):
        if not hasattr(obj, "metric_names"):  # half a task: the readers would know it, the engine not
            raise TypeError("it is a FrameSpec, not a TaskSpec")
        held = FRAME_SPECS.get(obj.name)
        if held is obj:  # its module registered it as it was imported
            return
        if held is not None:
            raise ValueError(f"a task named {clip(obj.name, 60)!r} is already registered")
        register_frame_spec(obj)
    elif callable(obj):
        obj()
    else:
        raise TypeError(f"it is a {type(obj).__name__}, neither a TaskSpec nor a callable that registers one")


def _plugin_warning(what: str, exc: BaseException) -> None:
    warnings.warn(f"{what}: {type(exc).__name__}: {clip(exc, 100)}", OLV2BenchWarning, stacklevel=3)


def as_task(task: Union[str, Task, FrameSpec]) -> Union[Task, str]:
    """The name of a registered task: the :class:`~olv2bench.constants.Task` of a built-in one, else the string.

    Raises
    ------
    ValueError
        No registered task (nor any of an installed package's) has that name.
    """
    if isinstance(task, FrameSpec):
        return task.task
    name = task.value if isinstance(task, Task) else task
    if not isinstance(name, str) or name not in FRAME_SPECS:
        load_plugins()
    if isinstance(name, str) and name in FRAME_SPECS:
        return FRAME_SPECS[name].task
    raise ValueError(f"task must be one of {list(FRAME_SPECS)}, got {task!r}")


def frame_spec(task: Union[str, Task, FrameSpec]) -> FrameSpec:
    """The :class:`FrameSpec` of a task name."""
    if isinstance(task, FrameSpec):
        return task
    found = as_task(task)
    return FRAME_SPECS[found.value if isinstance(found, Task) else found]


def whole_spec(task: Union[str, Task, FrameSpec]) -> FrameSpec:
    """The spec of a task with everything past its frames (formats, metrics): for a built-in task whose
    frame half alone is filed yet, :mod:`olv2bench.tasks` is imported first, which files the whole spec
    (the readers use this, so that ``from olv2bench.io import open_predictions`` works in a fresh process)."""
    spec = frame_spec(task)
    if not hasattr(spec, "metric_names") and _BUILTIN_TASKS not in sys.modules:
        importlib.import_module(_BUILTIN_TASKS)  # by name: the registry fills itself, as it loads plug-ins
        spec = frame_spec(spec.name)
    return spec


def spec_of_frame(frame: Any) -> Optional[FrameSpec]:
    """The registered task whose frame class ``frame`` is (None for none)."""
    for spec in FRAME_SPECS.values():
        if isinstance(frame, spec.frame_types):
            return spec
    return None


def claimant(inner: Mapping[str, Any]) -> Optional[FrameSpec]:
    """The task that claims a per-frame dict: the first other task that does, else the default task where it has its key."""
    default = FRAME_SPECS[DEFAULT_TASK]
    for spec in FRAME_SPECS.values():
        if spec is not default and spec.is_of(inner):
            return spec
    return default if default.frame_key in inner else None


def detect_task(frames: Mapping[Any, Any], key: str, *, source: Optional[str] = None,
                task: Union[None, str, Task] = None) -> Union[Task, str]:
    """The task of a collection ``{token: {key: frame dict}}``, from its first frame.

    With ``task`` given, check that the collection is of that task instead.
    A first frame that no task claims is of :data:`DEFAULT_TASK` (whose
    validation says what it lacks).

    Raises
    ------
    InputError
        ``task`` was given and the frames are of another task.
    """
    found: Optional[FrameSpec] = None
    for entry in frames.values():
        inner = entry.get(key) if isinstance(entry, Mapping) else None
        if isinstance(inner, Mapping):
            found = claimant(inner)
            if found is None and not _PLUGINS_LOADED[0]:
                load_plugins()
                found = claimant(inner)
            if found is None:
                found = FRAME_SPECS[DEFAULT_TASK]
        break
    if task is None:
        return found.task if found is not None else FRAME_SPECS[DEFAULT_TASK].task
    wanted = frame_spec(task)
    if found is not None and found.name != wanted.name:
        raise InputError(
            f"the frames are of the {found.name} task (they have {found.frame_key!r}), not {wanted.name}",
            source=source,
        )
    return wanted.task
