"""A MuJoCo model as viser meshes: moving bodies through mjviser, fixed geoms as switchable instances.

mjviser (``ViserMujocoScene``) converts the model's geoms to meshes (box, capsule and cylinder from
MuJoCo's half-sizes, meshes from the model's vertex and face arrays, textures where it can) and
moves one batched handle per body. It merges the geoms of fixed bodies into one static mesh per
body at build time, which would freeze the maze walls of whichever episode came first: the
environments switch fixed geoms on and off per episode by their alpha (``_set_walls``). So the
fixed geoms (planes aside) are drawn here instead, from mjviser's own per-geom conversion, as one
batched handle per distinct geometry; ``show_fixed`` shows the ones the model has on now (hidden
instances get scale 0, so the handles never change size), with a colour per instance. As in the
clips (MuJoCo's renderer) and in mjviser's bodies, geoms of the groups MuJoCo hides by default (3–5:
the kitchen's translucent blue collision boxes) are not drawn, and a geom whose material has a cube
texture from one image (the kitchen's metal, marble and wood) is drawn with that image
(``textured_mesh``), where mjviser would give it the material's flat colour (white).
"""

from __future__ import annotations

import copy
import dataclasses

import mujoco
import numpy as np
import trimesh
from PIL import Image
import viser
import viser.transforms as vtf
from mjviser import ViserMujocoScene
from mjviser.conversions import create_primitive_mesh, is_fixed_body, mujoco_mesh_to_trimesh

HIDDEN_SITE_GROUP = 5
"""mjviser hides site groups 3-5: the view draws the goal from the episode, not the model's sites."""
DRAWN_GEOM_GROUPS = np.asarray(mujoco.MjvOption().geomgroup, bool)
"""The geom groups MuJoCo's renderer draws by default (0–2), which the clips show and mjviser draws."""


def drawn_by_default(model: mujoco.MjModel, geom_id: int) -> bool:
    group = int(model.geom_group[geom_id])
    return 0 <= group < len(DRAWN_GEOM_GROUPS) and bool(DRAWN_GEOM_GROUPS[group])


def geom_mesh(model: mujoco.MjModel, geom_id: int) -> trimesh.Trimesh:
    """One geom as a mesh in the geom's own frame (mjviser's conversion; sizes as MuJoCo means them)."""
    if model.geom_type[geom_id] == mujoco.mjtGeom.mjGEOM_MESH:
        return mujoco_mesh_to_trimesh(model, geom_id)
    return create_primitive_mesh(model, geom_id)


def cube_texture(model: mujoco.MjModel, geom_id: int) -> int:
    """The id of the geom's material's cube texture when one image covers all six faces (a cube
    texture read from one file: width = height), else -1."""
    material = int(model.geom_matid[geom_id])
    texture = int(model.mat_texid[material, int(mujoco.mjtTextureRole.mjTEXROLE_RGB)]) if material >= 0 else -1
    if (texture < 0 or int(model.tex_type[texture]) != int(mujoco.mjtTexture.mjTEXTURE_CUBE)
            or model.tex_width[texture] != model.tex_height[texture] or model.tex_nchannel[texture] < 3):
        return -1
    return texture


def texture_image(model: mujoco.MjModel, texture: int) -> Image.Image:
    """A texture's RGB pixels as an image, rows as in the file (top first)."""
    width, height, channels, start = (int(model.tex_width[texture]), int(model.tex_height[texture]),
                                      int(model.tex_nchannel[texture]), int(model.tex_adr[texture]))
    pixels = model.tex_data[start:start + width * height * channels].reshape(height, width, channels)
    return Image.fromarray(np.ascontiguousarray(pixels[..., :3]).astype(np.uint8))


def textured_mesh(model: mujoco.MjModel, geom_id: int) -> trimesh.Trimesh | None:
    """The geom's mesh with its cube texture's image (``cube_texture``) projected onto each
    triangle along the axis its normal is closest to (box projection, in the geom's frame: a box gets
    the image once per face, as MuJoCo draws it; its top at the face's higher coordinate, trimesh's
    v = 1), repeated ``texrepeat`` times across the geom (per metre with ``texuniform``); None when
    the geom has no such texture."""
    texture = cube_texture(model, geom_id)
    if texture < 0:
        return None
    mesh = geom_mesh(model, geom_id)
    material = int(model.geom_matid[geom_id])
    corners = mesh.vertices[mesh.faces]  # (F, 3, 3)
    across = np.array([[1, 2], [0, 2], [0, 1]])[np.abs(mesh.face_normals).argmax(axis=1)]  # (F, 2) the image's axes
    low, extent = mesh.bounds[0][across][:, None], np.ptp(mesh.bounds, axis=0)[across][:, None]
    coords = np.take_along_axis(corners, np.repeat(across[:, None], 3, axis=1), axis=2) - low  # (F, 3, 2)
    repeat = model.mat_texrepeat[material]
    uv = coords * repeat if model.mat_texuniform[material] else coords / np.maximum(extent, 1e-9) * repeat
    textured = trimesh.Trimesh(corners.reshape(-1, 3), np.arange(3 * len(corners)).reshape(-1, 3), process=False)
    textured.visual = trimesh.visual.TextureVisuals(uv=uv.reshape(-1, 2), material=trimesh.visual.material.PBRMaterial(
        baseColorFactor=np.clip(model.mat_rgba[material], 0, 1), baseColorTexture=texture_image(model, texture),
        metallicFactor=0.0, roughnessFactor=1.0))
    return textured


def geom_rgba(model: mujoco.MjModel) -> np.ndarray:
    """(ngeom, 4) the colour each geom is drawn with: its material's, else its own; alpha 0 = off."""
    rgba = model.geom_rgba.copy()
    material = model.geom_matid >= 0
    rgba[material, :3] = model.mat_rgba[model.geom_matid[material], :3]
    rgba[material, 3] *= model.mat_rgba[model.geom_matid[material], 3]
    return rgba


@dataclasses.dataclass
class FixedGroup:
    """Fixed geoms sharing one geometry (and texture), drawn as instances of one batched mesh."""

    handle: viser.BatchedMeshHandle | viser.BatchedGlbHandle
    geom_ids: np.ndarray  # (N,) the geoms, in instance order
    textured: bool = False  # drawn with its texture: no colour per instance


class ModelScene:
    """The model's geometry under ``root`` in a viser scene; ``show_state`` places the bodies."""

    def __init__(self, server: viser.ViserServer, model: mujoco.MjModel, root: str = "/env") -> None:
        self.server = server
        self.model = model
        self.root = root
        plane = mujoco.mjtGeom.mjGEOM_PLANE
        self.fixed_geoms = np.array([g for g in range(model.ngeom)
                                     if is_fixed_body(model, model.geom_bodyid[g]) and model.geom_type[g] != plane
                                     and drawn_by_default(model, g)],
                                    dtype=np.int64)
        bodies_model = copy.deepcopy(model)  # mjviser tweaks the copy's visual settings, never the env's
        bodies_model.geom_rgba[self.fixed_geoms, 3] = 0.0  # mjviser skips these; drawn below
        bodies_model.site_group[:] = HIDDEN_SITE_GROUP
        self.bodies = ViserMujocoScene(server, bodies_model, num_envs=1)
        self.bodies.camera_tracking_enabled = False  # world coordinates, as the overlays are
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        self.fixed_groups = self._add_fixed_groups(data)
        self.show_fixed(geom_rgba(model)[:, 3] > 0)

    def _add_fixed_groups(self, data: mujoco.MjData) -> list[FixedGroup]:
        model = self.model
        by_geometry: dict[tuple, list[int]] = {}
        for g in self.fixed_geoms:
            key = (int(model.geom_type[g]), int(model.geom_dataid[g]), tuple(np.round(model.geom_size[g], 6)),
                   int(model.geom_matid[g]) if cube_texture(model, g) >= 0 else -1)
            by_geometry.setdefault(key, []).append(int(g))
        colors = (np.clip(geom_rgba(model)[:, :3], 0, 1) * 255).astype(np.uint8)
        groups = []
        with self.server.atomic():
            for index, geom_ids in enumerate(by_geometry.values()):
                ids = np.array(geom_ids)
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(ids[0])) or f"geom_{ids[0]}"
                placement = dict(batched_wxyzs=vtf.SO3.from_matrix(data.geom_xmat[ids].reshape(-1, 3, 3)).wxyz,
                                 batched_positions=data.geom_xpos[ids], batched_scales=np.ones((len(ids), 3)),
                                 lod="off", cast_shadow=False)
                textured = textured_mesh(model, ids[0])
                if textured is not None:
                    handle = self.server.scene.add_batched_meshes_trimesh(f"{self.root}/fixed/{index}_{name}", textured,
                                                                          **placement)
                else:
                    mesh = geom_mesh(model, ids[0])
                    handle = self.server.scene.add_batched_meshes_simple(
                        f"{self.root}/fixed/{index}_{name}", mesh.vertices, mesh.faces, batched_colors=colors[ids],
                        **placement)
                groups.append(FixedGroup(handle, ids, textured is not None))
        return groups

    def show_fixed(self, visible: np.ndarray, colors: np.ndarray | None = None) -> None:
        """Show the fixed geoms with ``visible[geom_id]``; ``colors`` (ngeom, 3) uint8 overrides the
        colours of the untextured ones (a textured geom keeps its image)."""
        with self.server.atomic():
            for group in self.fixed_groups:
                on = np.asarray(visible, bool)[group.geom_ids]
                group.handle.batched_scales = np.repeat(on[:, None].astype(np.float32), 3, axis=1)
                if colors is not None and not group.textured:
                    group.handle.batched_colors = np.asarray(colors, np.uint8)[group.geom_ids]

    def show_bodies(self, geom_ids, visible: bool) -> None:
        """Show or hide the moving bodies all of whose geoms are among ``geom_ids`` (the env's
        ``_see_through`` set: the arm above the gripper). mjviser draws one handle per group of
        bodies; its ``_mesh_groups`` list is read here (mjviser is pinned: 0.0.14)."""
        bodies = {int(self.model.geom_bodyid[g]) for g in geom_ids}
        with self.server.atomic():
            for group in self.bodies._mesh_groups:
                if bodies and set(np.asarray(group.body_ids).tolist()) <= bodies:
                    group.handle.visible = visible

    def show_state(self, data: mujoco.MjData) -> None:
        """Place every moving body as ``data`` has it (``xpos``/``xmat``, after kinematics)."""
        self.bodies.update_from_mjdata(data)
