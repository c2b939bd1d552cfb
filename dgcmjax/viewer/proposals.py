"""The 3D view of a grasp proposal (``python -m dgcmjax.commands.view grasps.json``).

What ``python -m dgcmjax.commands.propose --json`` wrote, with the experiences it names read back
from the database: the query's point cloud (object pixels magenta, the rest of the depth image
grey), the clustered grasps as grippers coloured by score (viridis, the best yellow), every
transferred proposal with the input ROI matched to its experience (red), and beside the query each
retrieved experience's own view (blue), ROI (red) and grasp. A dropdown picks what is shown.

Frames: the query's camera frame (OpenCV axes, metres) sits in the view's world frame turned by
``shapes.R_WORLD_CAMERA`` (z up, the camera looking along +y); each experience's crop is shown in
its own (possibly virtual, rolled) camera frame turned the same way and moved beside the query.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dgcmjax.experience.record import Experience
from dgcmjax.viewer import fields, shapes
from dgcmjax.viewer.fields import ViewInputError
from render.camera import backproject

if TYPE_CHECKING:
    import viser

OBJECT_COLOUR = (
    255,
    0,
    255,
)  # the query's object points (magenta: no other node or control has it)
SCENE_COLOUR = (170, 170, 170)  # the query's other depth returns (table, background) ...
SURROUNDINGS_RADIUS = 0.25  # ... within this many metres of the object's centroid
EXPERIENCE_COLOUR = (70, 150, 255)  # an experience's object points
ROI_COLOUR = (230, 20, 20)  # ROIs: the experience's and the input's matched to it
FAILED_GRIPPER_COLOUR = (120, 120, 120)  # the grasp of an experience that gave no proposal
SLOT_SPACING = 0.3  # metres between the query and the experiences beside it (a crop's width)
OVERVIEW = "clustered grasps and every experience"
#: The initial view (world frame, metres): it looks at the query object's centroid moved by
#: ``CAMERA_LOOK_OFFSET`` (towards the first experiences) from ``CAMERA_OFFSET`` away from there.
CAMERA_LOOK_OFFSET = np.array([0.2, 0.0, 0.0])
CAMERA_OFFSET = np.array([0.0, -0.5, 0.25])


@dataclass(frozen=True)
class ViewGrasp:
    """A clustered grasp: (4, 4) ``T_cam_grasp`` in the query camera frame, ``width`` metres,
    summed ``score``, the experiences of its members."""

    T_cam_grasp: np.ndarray
    width: float
    score: float
    experience_ids: tuple[int, ...]


@dataclass(frozen=True)
class ViewProposal:
    """A transferred proposal: pose and width as ``ViewGrasp``, its score (exp(-distance) times
    the transfer's agreement), the experience it came from and the input ROI matched to it,
    (M, 3) query-camera points."""

    T_cam_grasp: np.ndarray
    width: float
    score: float
    distance: float
    experience_id: int
    roi_points: np.ndarray


@dataclass(frozen=True)
class ProposalView:
    """Everything the view shows of one proposal run.

    Attributes:
        source: the grasps.json file.
        points: (N, 3) query-camera points of the depth image's returns (metres), every object
            pixel and every ``stride``-th other pixel.
        on_object: (N,) bool, the mask's pixels among them.
        grasps: the clustered grasps, best first. proposals: every transferred proposal.
        failures: (experience id, reason) of experiences that gave no grasp.
        experiences: the retrieved experiences by id (read from the database).
        distances: descriptor distance of each retrieved experience by id.
    """

    source: Path
    points: np.ndarray
    on_object: np.ndarray
    grasps: list[ViewGrasp]
    proposals: list[ViewProposal]
    failures: list[tuple[int, str]]
    experiences: dict[int, Experience]
    distances: dict[int, float]

    @property
    def object_centroid(self) -> np.ndarray:
        """(3,) mean of the query's object points, camera frame (metres)."""
        return self.points[self.on_object].mean(axis=0)


def query_points(
    depth_path: str, mask_path: str, intrinsics: Sequence[float], stride: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3) camera frame, metres; on_object (N,) bool) of a depth image and object
    mask: every object pixel with a return, and every ``stride``-th other pixel in each axis.

    Raises:
        ViewInputError: a missing or unreadable file, a depth that is not real-valued, a mask of
            another shape, or intrinsics ``(fx, fy, cx, cy)`` that are not four numbers with
            fx, fy > 0 and the principal point inside the image.
    """
    from dgcmjax.experience.image_io import InputFileError, read_image
    from render.preprocess import PreprocessError, as_metres, check_intrinsics

    try:
        depth = as_metres(read_image(fields.path_text(depth_path, "query.depth"), "depth"))
        mask = read_image(fields.path_text(mask_path, "query.mask"), "mask") != 0
        if mask.shape != depth.shape:
            raise ViewInputError(f"mask {mask.shape} does not match depth shape {depth.shape}")
        if isinstance(intrinsics, str | bytes) or not isinstance(intrinsics, Sequence):
            raise PreprocessError(f"intrinsics must be a list fx, fy, cx, cy, got {intrinsics!r}")
        if len(intrinsics) != 4 or any(isinstance(x, bool | str) for x in intrinsics):
            raise PreprocessError(
                f"intrinsics must be four numbers fx, fy, cx, cy, got {intrinsics!r}"
            )
        K = check_intrinsics(intrinsics, depth.shape)
    except (InputFileError, PreprocessError) as error:
        raise ViewInputError(f"query: {error}") from None
    valid = depth > 0
    sparse = np.zeros_like(valid)
    sparse[::stride, ::stride] = True
    keep = valid & (mask | sparse)
    if not (keep & mask).any():
        raise ViewInputError(f"the mask {mask_path} holds no pixel with depth in {depth_path}")
    return backproject(depth, K)[keep], mask[keep]


def experience_points(e: Experience) -> tuple[np.ndarray, np.ndarray]:
    """(points (M, 3) in the experience's camera frame, metres; in_roi (M,) bool) of the object
    pixels of an experience's crop."""
    on = e.mask & (e.depth_crop > 0)
    return backproject(e.depth_crop, e.K_crop)[on], e.roi[on]


def _existing(path: Any, base: Path) -> Path | None:
    """``path`` as given if it exists, else relative to ``base``; None when neither exists (or
    ``path`` is not a string)."""
    if not path or not isinstance(path, str):
        return None
    for candidate in (Path(path), base / path):
        if candidate.exists():
            return candidate
    return None


def load_proposal_view(path: str | Path, stride: int = 3) -> ProposalView:
    """Read a grasps.json of ``python -m dgcmjax.commands.propose`` and the experiences it names.

    Raises:
        ViewInputError: a missing or malformed file, a grasps.json written before propose
            recorded its query, a database that is missing, of another model, or lacks an id.
    """
    from dgcmjax.experience.database import ExperienceDB, ExperienceDBError

    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ViewInputError(f"{path} does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ViewInputError(f"{path} is not a JSON file: {error}") from None
    if not isinstance(data, dict) or "proposals" not in data or "grasps" not in data:
        raise ViewInputError(
            f"{path} is not the output of python -m dgcmjax.commands.propose --json"
        )
    query = data.get("query")
    if not isinstance(query, dict) or not {"depth", "mask", "intrinsics"} <= set(query):
        raise ViewInputError(
            f"{path} does not name the query's depth, mask and intrinsics (written by an older "
            "dgcmjax.commands.propose): run python -m dgcmjax.commands.propose --json again"
        )
    points, on_object = query_points(query["depth"], query["mask"], query["intrinsics"], stride)
    try:
        for key in ("grasps", "proposals", "failures", "nearest"):
            if not isinstance(data.get(key, []), list):
                raise ViewInputError(f"{key} must be a list, got {data[key]!r}")
        grasps = [
            ViewGrasp(
                fields.pose(g["T_cam_grasp"], f"grasp {i}"),
                fields.number(g["width"], f"grasp {i}'s width", positive=True),
                fields.number(g["score"], f"grasp {i}'s score"),
                tuple(fields.experience_id(k, f"grasp {i}'s experience") for k in g["experiences"]),
            )
            for i, g in enumerate(data["grasps"])
        ]
        proposals = [
            ViewProposal(
                fields.pose(p["T_cam_grasp"], f"proposal {i}"),
                fields.number(p["width"], f"proposal {i}'s width", positive=True),
                fields.number(p["score"], f"proposal {i}'s score"),
                fields.number(p["descriptor_distance"], f"proposal {i}'s descriptor_distance"),
                fields.experience_id(p["experience_id"], f"proposal {i}'s experience_id"),
                fields.points(p.get("roi_input_points", []), f"proposal {i}'s roi_input_points"),
            )
            for i, p in enumerate(data["proposals"])
        ]
        failures = [
            (
                fields.experience_id(f["experience_id"], f"failure {i}'s experience_id"),
                str(f["reason"]),
            )
            for i, f in enumerate(data.get("failures", []))
        ]
        distances = {
            fields.experience_id(n["id"], f"nearest {i}'s id"): fields.number(
                n["distance"], f"nearest {i}'s distance"
            )
            for i, n in enumerate(data.get("nearest", []))
        }
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        if isinstance(error, ViewInputError):
            raise ViewInputError(f"{path}: {error}") from None
        raise ViewInputError(f"{path}: a grasp or proposal is malformed ({error!r})") from None
    paths = data.get("paths", {})
    if not isinstance(paths, dict):
        raise ViewInputError(
            f'{path}: paths must be an object {{"db": DIR, "model": FILE}}, got {paths!r}'
        )
    base = path.parent
    db_dir = _existing(paths.get("db"), base) or _existing(data.get("db"), base)
    if db_dir is None:
        raise ViewInputError(f"the experience database {data.get('db')!r} named in {path} is gone")
    model = _existing(paths.get("model"), base) or _existing(data.get("model"), base)
    ids = sorted({p.experience_id for p in proposals} | {i for i, _ in failures})
    try:
        fingerprint = None
        if model is not None:
            from dgcmjax.network.loading import model_fingerprint

            fingerprint = model_fingerprint(model)
        with ExperienceDB.open(db_dir, model_fingerprint=fingerprint, readonly=True) as db:
            experiences = {e.id: e for e in db.get_many(ids)} if ids else {}
    except ExperienceDBError as error:
        raise ViewInputError(str(error)) from None
    except KeyError as error:  # an id the database lacks
        raise ViewInputError(
            f"{error.args[0]}: is it the database {path} was proposed from?"
        ) from None
    return ProposalView(
        path, points, on_object, grasps, proposals, failures, experiences, distances
    )


class ProposalScene:
    """A :class:`ProposalView` in a viser server: every node added once, ``select`` shows what
    one option of the GUI's dropdown names (``options``)."""

    def __init__(self, server: viser.ViserServer, view: ProposalView) -> None:
        self.server, self.view = server, view
        scene = server.scene
        R = shapes.R_WORLD_CAMERA
        q_wxyz = shapes.wxyz(R)
        self.centre = R @ view.object_centroid  # the query object's centroid, world frame
        scene.add_frame("/query", show_axes=False, wxyz=q_wxyz)
        scene.add_point_cloud(
            "/query/object",
            view.points[view.on_object],
            OBJECT_COLOUR,
            point_size=0.003,
            point_shading="flat",
        )
        around = view.points[~view.on_object]
        near = np.linalg.norm(around - view.object_centroid, axis=1) < SURROUNDINGS_RADIUS
        self.scene_points = scene.add_point_cloud(
            "/query/scene", around[near], SCENE_COLOUR, point_size=0.003, point_shading="flat"
        )
        self.grasp_nodes: list[Any] = []
        colours = shapes.score_colours(np.array([g.score for g in view.grasps]))
        for i, (g, colour) in enumerate(zip(view.grasps, colours, strict=True)):
            self.grasp_nodes.append(
                self._gripper(f"/query/grasps/{i}", g.T_cam_grasp, g.width, colour)
            )
        if view.grasps:
            best = view.grasps[0]
            self.grasp_nodes.append(
                scene.add_label(
                    "/query/grasps/best_label",
                    f"best: score {best.score:.2f}, {best.width * 100:.1f} cm",
                    position=best.T_cam_grasp[:3, 3] - 0.12 * best.T_cam_grasp[:3, 2],
                )
            )
        # Experiences beside the query, one slot each: proposals first, then failures.
        self.proposal_nodes: list[list[Any]] = []
        self.experience_nodes: dict[int, list[Any]] = {}
        slot_ids = [p.experience_id for p in view.proposals] + [i for i, _ in view.failures]
        self.slots = {eid: k for k, eid in enumerate(dict.fromkeys(slot_ids))}
        p_colours = shapes.score_colours(np.array([p.score for p in view.proposals]))
        gripper_colour = {
            p.experience_id: c for p, c in zip(view.proposals, p_colours, strict=True)
        }
        for k, (p, colour) in enumerate(zip(view.proposals, p_colours, strict=True)):
            nodes = [self._gripper(f"/query/proposals/{k}", p.T_cam_grasp, p.width, colour)]
            if len(p.roi_points):
                nodes.append(
                    scene.add_point_cloud(
                        f"/query/roi/{k}",
                        p.roi_points,
                        ROI_COLOUR,
                        point_size=0.004,
                        point_shading="flat",
                    )
                )
            self.proposal_nodes.append(nodes)
        reasons = dict(view.failures)
        for eid, slot in self.slots.items():
            e = view.experiences[eid]
            colour = gripper_colour.get(eid, np.array(FAILED_GRIPPER_COLOUR, np.uint8))
            self.experience_nodes[eid] = self._experience(e, slot, colour, reasons.get(eid))
        self.options = [OVERVIEW]
        self.option_targets: dict[str, tuple[str, int]] = {OVERVIEW: ("overview", -1)}
        for k, p in enumerate(view.proposals):
            name = f"proposal {k + 1}: from experience #{p.experience_id} (score {p.score:.2f})"
            self.options.append(name)
            self.option_targets[name] = ("proposal", k)
        for eid, reason in view.failures:
            name = f"experience #{eid}: no grasp ({reason})"
            self.options.append(name)
            self.option_targets[name] = ("failure", eid)
        look_at = self.centre + CAMERA_LOOK_OFFSET
        server.initial_camera.position = look_at + CAMERA_OFFSET
        server.initial_camera.look_at = look_at
        self.select(OVERVIEW)

    def _gripper(self, name: str, T: np.ndarray, width: float, colour: Sequence[int]) -> Any:
        vertices, faces = shapes.gripper_mesh(width)
        return self.server.scene.add_mesh_simple(
            name,
            vertices,
            faces,
            color=tuple(int(c) for c in colour),
            flat_shading=True,
            wxyz=shapes.wxyz(T[:3, :3]),
            position=T[:3, 3],
        )

    def slot_position(self, slot: int) -> np.ndarray:
        """(3,) world position of an experience slot's centroid: a row to the query's right."""
        return self.centre + np.array([SLOT_SPACING * (slot + 1), 0.0, 0.0])

    def _experience(
        self, e: Experience, slot: int, colour: Sequence[int], failure: str | None
    ) -> list[Any]:
        scene = self.server.scene
        R = shapes.R_WORLD_CAMERA
        points, in_roi = experience_points(e)
        centroid = points.mean(axis=0) if len(points) else np.zeros(3)
        name = f"/experiences/{e.id}"
        frame = scene.add_frame(
            name,
            show_axes=False,
            wxyz=shapes.wxyz(R),
            position=self.slot_position(slot) - R @ centroid,
        )
        nodes = [frame]
        nodes.append(
            scene.add_point_cloud(
                f"{name}/points",
                points[~in_roi],
                EXPERIENCE_COLOUR,
                point_size=0.005,
                point_shading="flat",
            )
        )
        if in_roi.any():
            nodes.append(
                scene.add_point_cloud(
                    f"{name}/roi",
                    points[in_roi],
                    ROI_COLOUR,
                    point_size=0.005,
                    point_shading="flat",
                )
            )
        nodes.append(self._gripper(f"{name}/grasp", e.T_cam_grasp, e.width, colour))
        text = f"#{e.id} {e.class_name or ''} d={self.view.distances.get(e.id, float('nan')):.2f}"
        if e.rotation_deg:
            text += f" rolled {e.rotation_deg:+.0f} deg"
        if failure is not None:
            text += f": no grasp ({failure})"
        nodes.append(
            scene.add_label(f"{name}/label", text, position=centroid - np.array([0.0, 0.09, 0.0]))
        )
        return nodes

    def select(self, option: str) -> None:
        """Show what ``option`` (one of ``options``) names: the overview (clustered grasps and
        every experience), one proposal (its gripper, the input ROI matched to its experience
        and that experience), or one experience that gave no grasp."""
        kind, index = self.option_targets[option]
        for node in self.grasp_nodes:
            node.visible = kind == "overview"
        for k, nodes in enumerate(self.proposal_nodes):
            for node in nodes:
                node.visible = kind == "proposal" and k == index
        shown = set(self.slots) if kind == "overview" else set()
        if kind == "proposal":
            shown = {self.view.proposals[index].experience_id}
        elif kind == "failure":
            shown = {index}
        for eid, nodes in self.experience_nodes.items():
            for node in nodes:
                node.visible = eid in shown
        self.selected = option


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def show_proposals(server: viser.ViserServer, view: ProposalView) -> ProposalScene:
    """Add ``view`` and its controls (a summary, what to show, the query's scene points) to
    ``server``; returns the scene (its ``select`` is what the dropdown calls)."""
    scene = ProposalScene(server, view)
    gui = server.gui
    best = view.grasps[0] if view.grasps else None
    lines = [
        f"**{view.source.name}**: {_count(len(view.grasps), 'grasp')} from "
        f"{_count(len(view.proposals), 'proposal')}; "
        f"{_count(len(view.failures), 'experience')} gave none.",
    ]
    if best is not None:
        lines.append(
            f"Best: score {best.score:.2f} from {_count(len(best.experience_ids), 'proposal')}, "
            f"width {best.width * 100:.1f} cm."
        )
    lines.append(
        "Magenta: the query object; grey: its surroundings; grippers by score (yellow best); "
        "blue: experiences; red: ROIs."
    )
    gui.add_markdown("\n\n".join(lines))
    dropdown = gui.add_dropdown("show", scene.options, initial_value=scene.options[0])
    dropdown.on_update(lambda _: scene.select(dropdown.value))
    toggle = gui.add_checkbox("query surroundings", initial_value=True)

    def _toggle(_: object) -> None:
        scene.scene_points.visible = toggle.value

    toggle.on_update(_toggle)
    return scene
