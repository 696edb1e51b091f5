"""The camera (known K and pose) and pybullet's CPU renderer (ER_TINY_RENDERER).

Rendering happens in a second DIRECT client holding visual copies of the objects and the gripper.
The static tote and ground are rendered once per sequence into a background image; each frame then
renders only the moving bodies and composites them over the background with a depth test, which is
exact (no antialiasing) and skips shading the tote floor every frame.

Each object's silhouette "rendered alone" (for px_count_all, bbox_obj and visib_fract) is exact: it is
the object's visible mask plus, where bodies in front of it may hide it, a render of the object only
through an off-axis projection restricted to that pixel window. The crop's pixel grid coincides with
the full image's, so it gives exactly the pixels a full-size render of the object alone would give,
at the cost of the window's pixels only (see `Renderer.silhouettes`; tested against full renders).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pybullet as p

from motpose_core.geometry import box_corners
from motpose_core.synth.scene import ShapeSpec, Tote

TOTE_RGBA = (0.32, 0.42, 0.52, 1.0)
GROUND_RGBA = (0.35, 0.33, 0.3, 1.0)
CROP_MARGIN_PX = 3
CROP_BOX_SCALE = 1.1  # bound the silhouette with a slightly larger box (meshes are only nearly centred)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: K for (width, height); x_cam = R_w2c @ x_world + t_w2c (optical frame)."""

    width: int
    height: int
    K: np.ndarray
    R_w2c: np.ndarray
    t_w2c: np.ndarray
    near: float = 0.05
    far: float = 6.0

    @classmethod
    def look_at(cls, width: int, height: int, fov_deg: float, eye, target) -> Camera:
        """A camera at `eye` looking at `target`; image x along world x, principal point centred."""
        eye, target = np.asarray(eye, dtype=np.float64), np.asarray(target, dtype=np.float64)
        z = target - eye
        z /= np.linalg.norm(z)
        x = np.array([1.0, 0.0, 0.0]) - z[0] * z
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        f = width / 2.0 / np.tan(np.deg2rad(fov_deg) / 2.0)
        K = np.array([[f, 0.0, width / 2.0 - 0.5], [0.0, f, height / 2.0 - 0.5], [0.0, 0.0, 1.0]])
        return cls(width, height, K, R, -R @ eye)

    @classmethod
    def above_tote(cls, width: int, height: int, tote: Tote, height_m: float, fov_deg: float,
                   tilt_deg: float = 0.0) -> Camera:
        """SynPick-like view: `height_m` from the floor centre, tilted by `tilt_deg` around x."""
        target = np.array([0.0, 0.0, tote.floor_z])
        a = np.deg2rad(tilt_deg)
        eye = target + height_m * np.array([0.0, -np.sin(a), np.cos(a)])
        return cls.look_at(width, height, fov_deg, eye, target)

    @property
    def centre(self) -> np.ndarray:
        return -self.R_w2c.T @ self.t_w2c

    def view_matrix(self) -> list[float]:
        """OpenGL view matrix (column-major): the optical frame with y and z flipped."""
        V = np.eye(4)
        V[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ self.R_w2c
        V[:3, 3] = np.diag([1.0, -1.0, -1.0]) @ self.t_w2c
        return V.T.flatten().tolist()

    def projection_matrix(self, x0: int = 0, y0: int = 0, width: int | None = None,
                          height: int | None = None) -> list[float]:
        """OpenGL projection (column-major) for the pixel window starting at (x0, y0) of this K.

        Pixel centres are integers (OpenCV); row 0 is the top row, as pybullet returns images.
        """
        w = self.width if width is None else width
        h = self.height if height is None else height
        fx, fy = self.K[0, 0], self.K[1, 1]
        cx, cy = self.K[0, 2] - x0, self.K[1, 2] - y0
        n, f = self.near, self.far
        P = np.array([
            [2 * fx / w, 0.0, 1.0 - 2.0 * (cx + 0.5) / w, 0.0],
            [0.0, 2 * fy / h, 2.0 * (cy + 0.5) / h - 1.0, 0.0],
            [0.0, 0.0, -(f + n) / (f - n), -2.0 * f * n / (f - n)],
            [0.0, 0.0, -1.0, 0.0],
        ])
        return P.T.flatten().tolist()

    def linear_depth(self, buffer: np.ndarray) -> np.ndarray:
        """pybullet's [0, 1] depth buffer to z along the optical axis (metres)."""
        n, f = self.near, self.far
        return f * n / (f - (f - n) * np.asarray(buffer, dtype=np.float32))

    def pose_in_camera(self, position: np.ndarray, R_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Model -> camera rotation (3, 3) and translation (3,) metres of a body's world pose."""
        return self.R_w2c @ R_world, self.R_w2c @ position + self.t_w2c


@dataclass
class FrameRender:
    """One composited frame: RGB (H, W, 3) uint8, depth (H, W) metres, labels (H, W) key or -1.

    `behind_background`: keys of bodies with pixels hidden by the tote (failed the depth test).
    """

    rgb: np.ndarray
    depth: np.ndarray
    labels: np.ndarray
    behind_background: set[int]


@dataclass
class Silhouette:
    """A body rendered alone, restricted to the image: `mask` (h, w) bool covers the window whose
    top-left pixel is (x0, y0). `bbox` (x, y, w, h) may extend beyond the image for truncated
    objects (as BOP's bbox_obj); (-1, -1, -1, -1) when the body projects to no pixel."""

    x0: int
    y0: int
    mask: np.ndarray
    bbox: tuple[int, int, int, int]

    @property
    def px_count(self) -> int:
        return int(np.count_nonzero(self.mask))

    def window(self, image: np.ndarray) -> np.ndarray:
        """The part of a full-size image (H, W, ...) under the mask's window."""
        h, w = self.mask.shape
        return image[self.y0:self.y0 + h, self.x0:self.x0 + w]


EMPTY_BBOX = (-1, -1, -1, -1)


def mask_bbox(mask: np.ndarray, x0: int = 0, y0: int = 0) -> tuple[int, int, int, int]:
    """x, y, w, h of a mask's pixels offset by (x0, y0); (-1, -1, -1, -1) when empty (as BOP)."""
    cols, rows = np.flatnonzero(mask.any(axis=0)), np.flatnonzero(mask.any(axis=1))
    if len(cols) == 0:
        return EMPTY_BBOX
    return (int(cols[0]) + x0, int(rows[0]) + y0, int(cols[-1] - cols[0]) + 1, int(rows[-1] - rows[0]) + 1)


class Renderer:
    """Visual copies of the moving bodies, keyed by the caller's instance keys."""

    def __init__(self, camera: Camera, tote: Tote, light_direction: np.ndarray) -> None:
        self.camera = camera
        self.client = p.connect(p.DIRECT)
        self._light = {"lightDirection": [float(v) for v in light_direction], "lightAmbientCoeff": 0.5,
                       "lightDiffuseCoeff": 0.6, "lightSpecularCoeff": 0.1, "shadow": 0}
        self._view = camera.view_matrix()
        self._proj = camera.projection_matrix()
        self._bodies: dict[int, tuple[int, ShapeSpec]] = {}
        self._textures: dict[str, int] = {}
        self._poses: dict[int, tuple[list[float], list[float]]] = {}
        self._park = camera.centre + camera.R_w2c.T @ np.array([1000.0, 0.0, 1.0])
        self.background_rgb, self._background_buffer = self._render_background(tote)
        self.background_depth = camera.linear_depth(self._background_buffer)

    def close(self) -> None:
        p.disconnect(self.client)

    def _render_background(self, tote: Tote) -> tuple[np.ndarray, np.ndarray]:
        c = self.client
        bodies = []
        for half, centre in tote.parts():
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half.tolist(), rgbaColor=list(TOTE_RGBA),
                                      physicsClientId=c)
            bodies.append(p.createMultiBody(0, -1, vis, basePosition=centre.tolist(), physicsClientId=c))
        ground = p.createVisualShape(p.GEOM_BOX, halfExtents=[5.0, 5.0, 0.005], rgbaColor=list(GROUND_RGBA),
                                     physicsClientId=c)
        bodies.append(p.createMultiBody(0, -1, ground, basePosition=[0, 0, -0.005], physicsClientId=c))
        rgb, depth, _ = self._render(self._proj, self.camera.width, self.camera.height)
        for body in bodies:
            p.removeBody(body, physicsClientId=c)
        return rgb.copy(), depth

    def _render(self, projection: list[float], width: int, height: int):
        _, _, rgba, depth, seg = p.getCameraImage(width, height, self._view, projection,
                                                  renderer=p.ER_TINY_RENDERER, physicsClientId=self.client,
                                                  **self._light)
        """RGB (h, w, 3) uint8, the raw [0, 1] depth buffer (h, w) and pybullet's segmentation (h, w)."""
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)
        depth = np.asarray(depth, dtype=np.float32).reshape(height, width)
        return rgba[:, :, :3], depth, np.asarray(seg, dtype=np.int32).reshape(height, width)

    def _texture(self, shape: ShapeSpec) -> int | None:
        if shape.texture is None:
            return None
        key = str(shape.texture)
        if key not in self._textures:
            self._textures[key] = p.loadTexture(key, physicsClientId=self.client)
        return self._textures[key]

    def sync(self, bodies: dict[int, tuple[ShapeSpec, np.ndarray, np.ndarray]]) -> None:
        """Make the visual scene hold exactly `bodies`: key -> (shape, position, quaternion xyzw)."""
        c = self.client
        for key in [k for k in self._bodies if k not in bodies]:
            p.removeBody(self._bodies.pop(key)[0], physicsClientId=c)
        self._poses = {}
        # The renderer draws bodies in creation order and shades only fragments that pass the depth
        # test: creating new bodies nearest first halves the cost of a pile seen from above.
        new = sorted((k for k in bodies if k not in self._bodies),
                     key=lambda k: float(self.camera.R_w2c[2] @ np.asarray(bodies[k][1])))
        for key in new:
            shape = bodies[key][0]
            body = p.createMultiBody(0, -1, shape.visual(c), physicsClientId=c)
            texture = self._texture(shape)
            if texture is not None:
                p.changeVisualShape(body, -1, textureUniqueId=texture, physicsClientId=c)
            self._bodies[key] = (body, shape)
        for key, (_, pos, quat) in bodies.items():
            self._poses[key] = (list(pos), list(quat))
            self._place(key)

    def _place(self, key: int, parked: bool = False) -> None:
        pos, quat = (self._park.tolist(), [0.0, 0.0, 0.0, 1.0]) if parked else self._poses[key]
        p.resetBasePositionAndOrientation(self._bodies[key][0], pos, quat, physicsClientId=self.client)

    def render(self) -> FrameRender:
        """Render the bodies and composite them over the background (depth test against the tote)."""
        rgb, buffer, seg = self._render(self._proj, self.camera.width, self.camera.height)
        lut = np.full(max([b for b, _ in self._bodies.values()], default=0) + 2, -1, dtype=np.int32)
        for key, (body, _) in self._bodies.items():
            lut[body] = key
        labels = lut[seg]  # seg -1 (nothing) indexes the last entry, which is -1
        hit = labels >= 0
        front = hit & (buffer < self._background_buffer)  # the depth buffer is monotonic in depth
        behind = {int(k) for k in np.unique(labels[hit & ~front])}
        labels[~front] = -1
        out_rgb, out_depth = self.background_rgb.copy(), self.background_depth.copy()
        np.copyto(out_rgb, rgb, where=front[..., None])
        out_depth[front] = self.camera.linear_depth(buffer[front])
        return FrameRender(out_rgb, out_depth, labels, behind)

    def silhouettes(self, frame: FrameRender) -> dict[int, Silhouette]:
        """Each synced body rendered alone (`frame`: this scene's render), exactly, cheaply.

        Body i's silhouette S lies inside the hull of its projected (slightly enlarged) box. A pixel
        of S that is not visible in `frame` shows a body in front of i there, one whose nearest box
        point is closer than i's farthest. So S equals i's visible pixels except inside the bounding
        box of the hull's pixels labelled by such bodies: only that box needs a render of i alone
        (the others parked far outside the view). Bodies hidden by the tote or cut by the image
        border get their whole window rendered (bbox_obj extends beyond the image).
        """
        boxes = {key: self._project_box(shape, *self._pose(key)) for key, (_, shape) in self._bodies.items()}
        out, todo = {}, []
        for key in self._bodies:
            window, hull, _, far = boxes[key]
            x0, y0, x1, y1 = window
            inside = x0 >= 0 and y0 >= 0 and x1 <= self.camera.width and y1 <= self.camera.height
            if hull is None or not inside or key in frame.behind_background:
                todo.append((key, window, None))
                continue
            labels = frame.labels[y0:y1, x0:x1]
            visible = labels == key
            in_hull = np.zeros(labels.shape, dtype=np.uint8)
            cv2.fillConvexPoly(in_hull, cv2.convexHull(np.round(hull - [x0, y0]).astype(np.int32)), 1)
            others = [k for k in np.unique(labels[(in_hull > 0) & (labels >= 0) & ~visible])
                      if boxes[int(k)][2] < far]
            hidden = (in_hull > 0) & np.isin(labels, others)
            sub = mask_bbox(hidden, x0, y0)
            if sub == EMPTY_BBOX:
                out[key] = Silhouette(x0, y0, visible, mask_bbox(visible, x0, y0))
            else:
                todo.append((key, (sub[0], sub[1], sub[0] + sub[2], sub[1] + sub[3]), (x0, y0, visible)))
        for key in self._bodies:
            self._place(key, parked=True)
        for key, window, partial in todo:
            self._place(key)
            alone = self._render_alone(window)
            self._place(key, parked=True)
            if partial is None:
                out[key] = alone
            else:
                x0, y0, visible = partial
                mask = visible.copy()
                h, w = alone.mask.shape
                mask[alone.y0 - y0:alone.y0 - y0 + h, alone.x0 - x0:alone.x0 - x0 + w] |= alone.mask
                out[key] = Silhouette(x0, y0, mask, mask_bbox(mask, x0, y0))
        for key in self._bodies:
            self._place(key)
        return out

    def _pose(self, key: int) -> tuple[np.ndarray, np.ndarray]:
        pos, quat = self._poses[key]
        return np.asarray(pos), np.asarray(p.getMatrixFromQuaternion(quat), dtype=np.float64).reshape(3, 3)

    def _project_box(self, shape: ShapeSpec, pos: np.ndarray, R: np.ndarray):
        """Pixel window (x0, y0, x1, y1) bounding the body's projection (at most 3x the image), the
        projected corners (8, 2) of its enlarged box (None when behind the camera), and the box's
        nearest and farthest depth."""
        cam = self.camera
        W, H = cam.width, cam.height
        R_c, t_c = cam.pose_in_camera(pos, R)
        pts = box_corners(shape.extents * CROP_BOX_SCALE) @ R_c.T + t_c
        near, far = float(pts[:, 2].min()), float(pts[:, 2].max())
        if near <= cam.near:
            return (-W, -H, 2 * W, 2 * H), None, near, far
        uv = pts @ cam.K.T
        uv = uv[:, :2] / uv[:, 2:3]
        x0, y0 = np.floor(uv.min(axis=0)).astype(int) - CROP_MARGIN_PX
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + CROP_MARGIN_PX + 1
        window = (max(int(x0), -W), max(int(y0), -H), min(int(x1), 2 * W), min(int(y1), 2 * H))
        return window, uv, near, far

    def _render_alone(self, window: tuple[int, int, int, int]) -> Silhouette:
        """The only unparked body rendered through the pixel window (x0, y0, x1, y1)."""
        cam = self.camera
        x0, y0, x1, y1 = window
        ix0, iy0 = min(max(x0, 0), cam.width), min(max(y0, 0), cam.height)
        ix1, iy1 = max(min(x1, cam.width), ix0), max(min(y1, cam.height), iy0)
        if x1 <= x0 or y1 <= y0:
            return Silhouette(ix0, iy0, np.zeros((iy1 - iy0, ix1 - ix0), dtype=bool), EMPTY_BBOX)
        _, _, seg = self._render(cam.projection_matrix(x0, y0, x1 - x0, y1 - y0), x1 - x0, y1 - y0)
        crop = seg >= 0
        return Silhouette(ix0, iy0, crop[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0], mask_bbox(crop, x0, y0))
