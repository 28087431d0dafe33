"""A SceneSpec built in PyBullet: rendering (RGB, depth, segmentation),
sphere collision queries for the discrete mode and contact physics for the
dynamic mode. One World owns one PyBullet client (DIRECT by default)."""

from __future__ import annotations

import contextlib
import importlib.util
import math
import os
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pybullet as p
from pybullet_utils import bullet_client

from . import catalog
from .scene import SceneSpec

DRONE_RADIUS_M = 0.12
"""Collision sphere of the drone (a small indoor quadrotor)."""
PROBE_PARK_M = (0.0, 0.0, -10.0)  # where the collision probe waits between tests, below every scene


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole RGB-D camera fixed to the drone body, pitched down by ``pitch_deg``."""

    width_px: int = 128
    height_px: int = 128
    fov_deg: float = 90.0
    pitch_deg: float = 30.0
    near_m: float = 0.05
    far_m: float = 20.0

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if not 16 <= v <= 300:
                raise ValueError(f"camera {name}={v} outside the supported 16..300")
        if not 30.0 <= self.fov_deg <= 150.0:
            raise ValueError(f"camera fov_deg={self.fov_deg} outside 30..150")
        if not -60.0 <= self.pitch_deg <= 90.0:
            raise ValueError(f"camera pitch_deg={self.pitch_deg} outside -60..90")

    @property
    def fy_px(self) -> float:
        return (self.height_px / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)

    @property
    def fx_px(self) -> float:
        return self.fy_px  # square pixels; PyBullet's FOV is vertical

    @property
    def cx_px(self) -> float:
        return self.width_px / 2.0 - 0.5

    @property
    def cy_px(self) -> float:
        return self.height_px / 2.0 - 0.5

    @property
    def hfov_rad(self) -> float:
        return 2.0 * math.atan((self.width_px / 2.0) / self.fx_px)

    @property
    def pitch_rad(self) -> float:
        return math.radians(self.pitch_deg)


def _texture_dir() -> Path:
    root = Path(os.environ.get("AION_CACHE", Path.home() / ".cache" / "aion")) / "textures"
    root.mkdir(parents=True, exist_ok=True)
    return root


def texture_file(name: str) -> str:
    """Procedural texture PNG (grey pattern; the body colour tints it), made once and cached."""
    path = _texture_dir() / f"{name}.png"
    if path.exists():
        return str(path)
    n = 64
    yy, xx = np.mgrid[0:n, 0:n]
    if name == "stripes" or name == "vstripes":
        img = np.where((xx // 8) % 2 == 0, 255, 150)
    elif name == "hstripes":
        img = np.where((yy // 8) % 2 == 0, 255, 150)
    elif name == "checker":
        img = np.where(((xx // 16) + (yy // 16)) % 2 == 0, 255, 170)
    elif name == "mirror":
        img = 200 + 55 * np.sin((xx + yy) / 9.0)
    else:  # noise
        rng = np.random.default_rng(7)
        img = cv2.GaussianBlur(rng.uniform(150, 255, (n, n)).astype(np.float32), (5, 5), 0)
    img = np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    fd, tmp = tempfile.mkstemp(suffix=".png", dir=path.parent)
    os.close(fd)
    cv2.imwrite(tmp, img)
    os.replace(tmp, path)  # atomic: concurrent workers never read a half-written file
    return str(path)


@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


_CUBE_OBJ = """# unit cube, one UV square per face (primitive boxes carry no UVs in TinyRenderer)
v -0.5 -0.5 -0.5
v 0.5 -0.5 -0.5
v 0.5 0.5 -0.5
v -0.5 0.5 -0.5
v -0.5 -0.5 0.5
v 0.5 -0.5 0.5
v 0.5 0.5 0.5
v -0.5 0.5 0.5
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vn 0 0 -1
vn 0 0 1
vn 0 -1 0
vn 0 1 0
vn -1 0 0
vn 1 0 0
f 1/1/1 4/4/1 3/3/1
f 1/1/1 3/3/1 2/2/1
f 5/1/2 6/2/2 7/3/2
f 5/1/2 7/3/2 8/4/2
f 1/1/3 2/2/3 6/3/3
f 1/1/3 6/3/3 5/4/3
f 4/1/4 8/4/4 7/3/4
f 4/1/4 7/3/4 3/2/4
f 1/1/5 5/2/5 8/3/5
f 1/1/5 8/3/5 4/4/5
f 2/1/6 3/2/6 7/3/6
f 2/1/6 7/3/6 6/4/6
"""


def cube_mesh_file() -> str:
    """A textured unit-cube OBJ in the cache (written atomically once)."""
    path = _texture_dir() / "unit_cube.obj"
    if not path.exists():
        fd, tmp = tempfile.mkstemp(suffix=".obj", dir=path.parent)
        with os.fdopen(fd, "w") as f:
            f.write(_CUBE_OBJ)
        os.replace(tmp, path)
    return str(path)


def yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


class World:
    """PyBullet scene. ``renderer``: "tiny" (CPU, default) or "egl" (hardware, if the plugin loads)."""

    def __init__(self, spec: SceneSpec, camera: CameraConfig | None = None, renderer: str = "tiny") -> None:
        if renderer not in ("tiny", "egl"):
            raise ValueError(f"renderer {renderer!r} unknown; valid: ['tiny', 'egl']")
        self.spec = spec
        self.camera = camera or CameraConfig()
        with _quiet_stdout():  # the C library prints "argv[0]=" on every connect
            self.bc = bullet_client.BulletClient(connection_mode=p.DIRECT)
        self.bc.setGravity(0, 0, 0)
        self._renderer = p.ER_TINY_RENDERER
        if renderer == "egl":
            self._load_egl()
            self._renderer = p.ER_BULLET_HARDWARE_OPENGL
        self._textures: dict[str, int] = {}
        body_instance: dict[int, int] = {}
        for sb in spec.structure:
            uid = self._body([("box", (0, 0, 0), sb.half_m, sb.color)], sb.center_m, 0.0, sb.texture)
            body_instance[uid] = -1
        self.instance_class: dict[int, str] = {}
        for o in spec.objects:
            parts = [(pt.shape, pt.center_m, pt.half_m, pt.color or o.color) for pt in o.parts]
            uid = self._body(parts, o.position_m, o.yaw_rad, o.texture)
            body_instance[uid] = o.instance_id
            self.instance_class[o.instance_id] = o.class_name
        n = max(body_instance) + 16  # headroom: probe and drone bodies come later (no visuals)
        self.body_to_instance = np.full(n + 1, -1, dtype=np.int32)  # index uid+1 so seg -1 maps to -1
        for uid, iid in body_instance.items():
            self.body_to_instance[uid + 1] = iid
        max_iid = max([0, *self.instance_class])
        self.instance_to_class = np.full(max_iid + 2, -1, dtype=np.int32)  # index iid+1
        for iid, name in self.instance_class.items():
            self.instance_to_class[iid + 1] = catalog.CLASS_INDEX[name]
        self.solids = frozenset(body_instance)  # what a probe tests against: never the probe or a drone body
        self.probe = self.bc.createMultiBody(0, self.bc.createCollisionShape(p.GEOM_SPHERE, radius=DRONE_RADIUS_M), -1, PROBE_PARK_M)
        self._proj = self.bc.computeProjectionMatrixFOV(
            self.camera.fov_deg, self.camera.width_px / self.camera.height_px, self.camera.near_m, self.camera.far_m
        )

    def _body(self, parts: list, pos: tuple[float, float, float], yaw: float, texture: str) -> int:
        bc = self.bc
        ctype, chalf, cpos = [], [], []
        vtype, vhalf, vrad, vlen, vcol, vpos, vfile, vscale = [], [], [], [], [], [], [], []
        for shape, center, half, color in parts:
            ctype.append(p.GEOM_BOX)
            chalf.append(list(half))
            cpos.append(list(center))
            g = {"box": p.GEOM_BOX, "cylinder": p.GEOM_CYLINDER, "sphere": p.GEOM_SPHERE}[shape]
            textured_box = bool(texture) and shape == "box"
            vtype.append(p.GEOM_MESH if textured_box else g)
            vfile.append(cube_mesh_file() if textured_box else "")
            vscale.append([2 * h for h in half] if textured_box else [1.0, 1.0, 1.0])
            vhalf.append(list(half))
            vrad.append(float(min(half[0], half[1])) if shape == "cylinder" else float(min(half)))
            vlen.append(float(2 * half[2]))
            vcol.append([*color, 1.0])
            vpos.append(list(center))
        col = bc.createCollisionShapeArray(ctype, halfExtents=chalf, collisionFramePositions=cpos)
        vis = bc.createVisualShapeArray(
            vtype, halfExtents=vhalf, radii=vrad, lengths=vlen, rgbaColors=vcol, visualFramePositions=vpos,
            fileNames=vfile, meshScales=vscale,
        )
        uid = bc.createMultiBody(0, col, vis, list(pos), yaw_quat(yaw))
        if texture:
            if texture not in self._textures:
                self._textures[texture] = bc.loadTexture(texture_file(texture))
            bc.changeVisualShape(uid, -1, textureUniqueId=self._textures[texture])
        return uid

    def _load_egl(self) -> None:
        """PyBullet's EGL plugin is the ``eglRenderer`` extension module: it loads by its file path, not by
        a bare name (which fails everywhere). Where no GPU exists, Mesa's llvmpipe serves EGL on the CPU."""
        spec = importlib.util.find_spec("eglRenderer")
        if spec is None or spec.origin is None:
            raise RuntimeError("renderer='egl': this pybullet has no eglRenderer module; use renderer='tiny'")
        with _quiet_stdout():  # the plugin prints the GL vendor on load and on unload
            plugin = self.bc.loadPlugin(spec.origin, "_eglRendererPlugin")
        if plugin < 0:
            raise RuntimeError(f"renderer='egl': {spec.origin} failed to load (no EGL display?); use renderer='tiny'")

    def close(self) -> None:
        if self.bc is not None:
            with _quiet_stdout():  # the EGL plugin says goodbye on stdout
                self.bc.disconnect()
            self.bc = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    # -- sensing ----------------------------------------------------------------
    def render(self, position_m: np.ndarray, yaw_rad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """RGB (uint8 HxWx3), depth along the optical axis (float32 m), instance ids (int32, -1 none)."""
        cam = self.camera
        cp, sp = math.cos(cam.pitch_rad), math.sin(cam.pitch_rad)
        fwd = np.array([math.cos(yaw_rad) * cp, math.sin(yaw_rad) * cp, -sp])
        up = np.array([math.cos(yaw_rad) * sp, math.sin(yaw_rad) * sp, cp])
        eye = np.asarray(position_m, dtype=float)
        view = self.bc.computeViewMatrix(eye.tolist(), (eye + fwd).tolist(), up.tolist())
        light = self.spec.lighting
        _, _, rgba, zbuf, seg = self.bc.getCameraImage(
            cam.width_px,
            cam.height_px,
            view,
            self._proj,
            renderer=self._renderer,
            lightDirection=list(light.direction),
            lightColor=list(light.color),
            lightAmbientCoeff=light.ambient,
            lightDiffuseCoeff=light.diffuse,
            lightSpecularCoeff=light.specular,
            shadow=0,
        )
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(cam.height_px, cam.width_px, 4)
        zbuf = np.asarray(zbuf, dtype=np.float32).reshape(cam.height_px, cam.width_px)
        seg = np.asarray(seg, dtype=np.int32).reshape(cam.height_px, cam.width_px)
        n, f = cam.near_m, cam.far_m
        depth = (f * n / (f - (f - n) * zbuf)).astype(np.float32)
        seg = np.where(seg >= 0, seg & ((1 << 24) - 1), -1)
        instances = self.body_to_instance[seg + 1]  # seg is -1 (nothing) or a body id of this world
        return np.ascontiguousarray(rgba[..., :3]), depth, instances

    def class_seg(self, instances: np.ndarray) -> np.ndarray:
        """Class index per pixel (sim.catalog.CLASS_INDEX), -1 for structure/background."""
        return self.instance_to_class[instances + 1]

    # -- collision ----------------------------------------------------------------
    def sphere_collides(self, position_m: np.ndarray) -> bool:
        """True when a sphere of the drone's radius at ``position_m`` touches a solid of the scene.

        The drone's own body is no solid (a probe beside it would always "hit" it), and the probe is parked
        again afterwards: left where it tested, it is a static body the dynamic-mode drone would bump into.
        """
        pos = np.asarray(position_m, dtype=float)
        self.bc.resetBasePositionAndOrientation(self.probe, pos.tolist(), (0, 0, 0, 1))
        r = DRONE_RADIUS_M + 1e-3
        try:
            hits = self.bc.getOverlappingObjects((pos - r).tolist(), (pos + r).tolist()) or []
            return any(uid in self.solids and self.bc.getClosestPoints(self.probe, uid, 0.0) for uid, _link in hits)
        finally:
            self.bc.resetBasePositionAndOrientation(self.probe, PROBE_PARK_M, (0, 0, 0, 1))
