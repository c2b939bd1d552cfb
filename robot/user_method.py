"""A user's own grasp method in the experiments: ``PATH.py:FUNCTION`` or ``package.module:FUNCTION``.

The function is called with keyword arguments (docs/design.md section 6, "Plugging in your own
method"): ``depth`` (H, W) float32 metres, 0 where there is no return; ``K`` (3, 3) pixels;
``masks``, a list of (H, W) bool segmentations (one, the target's, in the single-object trials);
``T_world_camera`` (4, 4), the OpenCV camera frame in the z-up world, metres; ``rng``, a
``numpy.random.Generator`` seeded by the trial. It returns grasps for the scene, best first, in
the camera frame and the gripper convention of section 2 (origin between the fingertips, z the
approach, x the closing direction, width the opening in metres), as plain values:

- a list of dicts ``{"T_cam_grasp": (4, 4), "width": metres}``, or one such dict whose values are
  stacked, ``{"T_cam_grasp": (N, 4, 4), "width": (N,)}``; each may add ``"score"`` (larger is
  better; the order alone ranks) and ``"kind"`` (a label in the candidate log);
- ``[]`` or ``None``: nothing to propose.

A function that raises, returns nothing, or returns what is not grasps (NaN, wrong shapes, a
mirrored or scaled rotation, width <= 0) makes a failed attempt, ``Proposals.failure`` set to
'method-error', 'no-proposal' or 'bad-proposal' with the detail; a run goes on.
:func:`from_gripper` and :func:`to_gripper` convert poses of another gripper's convention.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import sys
import traceback
import zlib
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from robot.baselines import Candidate
from robot.observation import Observation, Proposals

ARGUMENTS = ("depth", "K", "masks", "T_world_camera", "rng")  # what the function is called with
KEYS = ("T_cam_grasp", "width", "score", "kind")  # what a returned grasp may hold
ROTATION_TOLERANCE = 1e-3  # |R^T R - I| above this is a wrong matrix, not float32 rounding
PANDA_TIP_M = 0.1034  # Franka Panda: hand frame origin to the point between the fingertips


class UserMethodError(ValueError):
    """A ``--method`` spec that loads no function: the message names the problem and the fix."""


class BadProposal(ValueError):
    """A function's answer that is not grasps: the message says what is wrong with it."""


def _import(target: str):
    """The module of a ``--method`` target: a file (run under a name of its own) or a module."""
    if not (target.endswith(".py") or "/" in target or "\\" in target):
        return importlib.import_module(target)
    path = Path(target)
    if not path.is_file():
        raise UserMethodError(f"no file {target} (PATH.py:FUNCTION names an existing file)")
    module_name = f"dgcm_user_{path.stem}_{zlib.crc32(str(path.resolve()).encode()):08x}"
    module_spec = importlib.util.spec_from_file_location(module_name, path)
    if module_spec is None or module_spec.loader is None:
        raise UserMethodError(f"{target} cannot be imported as Python")
    module = importlib.util.module_from_spec(module_spec)
    sys.modules[module_name] = module  # as an import would (dataclasses, pickling)
    try:
        module_spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[module_name]
        raise
    return module


def load_function(spec: str) -> Callable:
    """The function named by ``PATH.py:FUNCTION`` or ``package.module:FUNCTION``, checked to
    take :data:`ARGUMENTS` as keywords (the module is imported: its code runs).

    Raises:
        UserMethodError: no such file, module or function, an import that raises, or a
            function that cannot take the arguments.
    """
    target, _, name = spec.rpartition(":")
    if not target or not name.isidentifier():
        raise UserMethodError(f"{spec!r} is not PATH.py:FUNCTION or package.module:FUNCTION")
    try:
        module = _import(target)
    except UserMethodError:
        raise
    except ModuleNotFoundError as error:
        if error.name and (target == error.name or target.startswith(f"{error.name}.")):
            raise UserMethodError(
                f"no module {error.name} (package.module:FUNCTION needs it on the Python path; "
                "or give the file, PATH.py:FUNCTION)"
            ) from None
        raise UserMethodError(f"importing {target} raised ModuleNotFoundError: {error}") from error
    except Exception as error:
        kind = type(error).__name__
        raise UserMethodError(f"importing {target} raised {kind}: {error}") from error
    function = getattr(module, name, None)
    if function is None:
        raise UserMethodError(f"{target} has no function {name}")
    if not callable(function):
        raise UserMethodError(f"{target}'s {name} is not a function ({type(function).__name__})")
    try:
        inspect.signature(function).bind(**dict.fromkeys(ARGUMENTS))
    except TypeError as error:
        raise UserMethodError(
            f"{name} must take the keyword arguments {', '.join(ARGUMENTS)} (add **kwargs "
            f"to leave some unnamed): {error}"
        ) from None
    except ValueError:  # no signature to check (a builtin): the call will tell
        pass
    return function


def _stacked(answer: Mapping | list | tuple) -> list[Mapping]:
    """The grasps of an answer as one mapping each."""
    if isinstance(answer, Mapping):
        poses = np.asarray(answer.get("T_cam_grasp", np.eye(4)), dtype=object)
        if poses.ndim <= 2:  # one grasp (or a malformed one, for the checks to name)
            return [answer]
        values = {key: np.asarray(v, dtype=object) for key, v in answer.items()}
        lengths = {key: len(v) if v.ndim else None for key, v in values.items()}
        if set(lengths.values()) != {len(poses)}:
            raise BadProposal(
                f"stacked values must hold one entry a grasp ({len(poses)} poses): {lengths}"
            )
        return [{key: v[i] for key, v in values.items()} for i in range(len(poses))]
    if isinstance(answer, list | tuple):
        for i, grasp in enumerate(answer):
            if not isinstance(grasp, Mapping):
                raise BadProposal(f"grasp {i} is a {type(grasp).__name__}, not a dict")
        return list(answer)
    raise BadProposal(
        f"returned a {type(answer).__name__}: return a list of "
        '{"T_cam_grasp": (4, 4), "width": metres} dicts, or one dict of stacked values'
    )


def candidates_from(answer: Mapping | list | tuple, kind: str) -> list[Candidate]:
    """The :class:`Candidate` grasps of a function's answer (module docstring), best first:
    rotations re-orthonormalised, ``score`` when absent falling from N for the first to 1.

    Raises:
        BadProposal: the answer or one of its grasps is malformed (the message names which).
    """
    grasps = _stacked(answer)
    candidates = []
    for i, grasp in enumerate(grasps):
        unknown = sorted(set(grasp) - set(KEYS))
        missing = [key for key in KEYS[:2] if key not in grasp]
        if unknown or missing:
            what = [f"unknown key {k!r}" for k in unknown] + [f"no {k!r}" for k in missing]
            raise BadProposal(f"grasp {i}: {', '.join(what)} (keys: {', '.join(KEYS)})")
        try:
            T = np.asarray(grasp["T_cam_grasp"], dtype=np.float64)
            width, score = (
                np.asarray(value, dtype=np.float64)
                for value in (grasp["width"], grasp.get("score", len(grasps) - i))
            )
        except (TypeError, ValueError) as error:
            raise BadProposal(f"grasp {i}: not numbers ({error})") from None
        if width.ndim or score.ndim:
            raise BadProposal(f"grasp {i}: its width and score must be single numbers")
        width, score = float(width), float(score)
        if T.shape != (4, 4):
            raise BadProposal(f"grasp {i}: T_cam_grasp has shape {T.shape}, not (4, 4)")
        if not (np.isfinite(T).all() and np.isfinite(width) and np.isfinite(score)):
            raise BadProposal(f"grasp {i}: NaN or infinity in its pose, width or score")
        if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
            raise BadProposal(f"grasp {i}: T_cam_grasp's last row is {T[3]}, not [0, 0, 0, 1]")
        R = T[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > ROTATION_TOLERANCE or np.linalg.det(R) < 0:
            raise BadProposal(f"grasp {i}: T_cam_grasp's rotation is not a rotation (det +1)")
        if width <= 0:
            raise BadProposal(f"grasp {i}: width {width} m is not positive")
        u, _, vt = np.linalg.svd(R)
        T[:3, :3] = u @ vt
        candidates.append(Candidate(T, width, score, kind=str(grasp.get("kind", kind))))
    return candidates


class UserMethod:
    """A user's function as a method of the experiments (module docstring)."""

    def __init__(self, function: Callable, name: str) -> None:
        self.function, self.name = function, name

    def propose_scene(
        self,
        depth: np.ndarray,
        K: np.ndarray,
        masks: list[np.ndarray],
        T_world_camera: np.ndarray,
        rng: np.random.Generator,
    ) -> Proposals:
        """The function's grasps for a scene of one or more segmented objects (``masks``, each
        (H, W) bool), or the failure that stands for them; the function gets copies."""
        try:
            answer = self.function(
                depth=np.array(depth, dtype=np.float32),
                K=np.array(K, dtype=np.float64),
                masks=[np.array(m, dtype=bool) for m in masks],
                T_world_camera=np.array(T_world_camera, dtype=np.float64),
                rng=rng,
            )
        except Exception as error:
            trace = traceback.format_exc(limit=-3)
            detail = f"{self.name} raised {type(error).__name__}: {error}\n{trace}"
            return Proposals([], source=self.name, failure=("method-error", detail))
        if answer is None:
            detail = f"{self.name} returned None (return [] to propose nothing)"
            return Proposals([], source=self.name, failure=("no-proposal", detail))
        try:
            candidates = candidates_from(answer, self.name)
        except BadProposal as error:
            return Proposals(
                [], source=self.name, failure=("bad-proposal", f"{self.name}: {error}")
            )
        return Proposals(candidates, source=self.name)

    def propose(self, observation: Observation, rng: np.random.Generator) -> Proposals:
        """:meth:`propose_scene` for one segmented object."""
        if observation.T_world_camera is None:
            raise ValueError("a user's method needs the camera pose (Observation.T_world_camera)")
        masks = [observation.segmentation.mask]
        return self.propose_scene(
            observation.depth, observation.K, masks, observation.T_world_camera, rng
        )


def load_user_method(spec: str) -> UserMethod:
    """The method of ``PATH.py:FUNCTION`` or ``package.module:FUNCTION``, named FUNCTION.

    Raises:
        UserMethodError: see :func:`load_function`.
    """
    return UserMethod(load_function(spec), spec.rpartition(":")[2])


def _check_axes(approach: int, closing: int) -> None:
    if approach == closing or not {approach, closing} <= {0, 1, 2}:
        raise ValueError(f"approach {approach} and closing {closing} must be two of 0, 1, 2")


def from_gripper(
    T_cam_other: np.ndarray, approach: int = 2, closing: int = 0, tip_m: float = PANDA_TIP_M
) -> np.ndarray:
    """(4, 4) T_cam_grasp of a grasp given in another gripper's convention: its frame's axis
    ``approach`` (0, 1, 2 for x, y, z) points towards the object, axis ``closing`` runs finger
    to finger, and the point between its fingertips lies ``tip_m`` metres along the approach from
    its origin. Defaults: a Franka Panda hand (approach z, closing x, 0.1034 m)."""
    _check_axes(approach, closing)
    T_cam_other = np.asarray(T_cam_other, dtype=np.float64)
    z, x = T_cam_other[:3, approach], T_cam_other[:3, closing]
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, np.cross(z, x), z
    T[:3, 3] = T_cam_other[:3, 3] + tip_m * z
    return T


def to_gripper(
    T_cam_grasp: np.ndarray, approach: int = 2, closing: int = 0, tip_m: float = PANDA_TIP_M
) -> np.ndarray:
    """(4, 4) pose in another gripper's convention of a T_cam_grasp, the inverse of
    :func:`from_gripper` (its third axis completes a right-handed frame)."""
    _check_axes(approach, closing)
    T_cam_grasp = np.asarray(T_cam_grasp, dtype=np.float64)
    third = 3 - approach - closing
    sign = 1.0 if (approach - closing) % 3 == 2 else -1.0  # axes x, y, z cyclic: third = a x c
    T = np.eye(4)
    T[:3, approach], T[:3, closing] = T_cam_grasp[:3, 2], T_cam_grasp[:3, 0]
    T[:3, third] = sign * np.cross(T_cam_grasp[:3, 2], T_cam_grasp[:3, 0])
    T[:3, 3] = T_cam_grasp[:3, 3] - tip_m * T_cam_grasp[:3, 2]
    return T
