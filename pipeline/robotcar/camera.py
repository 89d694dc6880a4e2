"""Cameras: Bayer PNG images (read with demosaicing, write by mosaicking), camera models
(``models/<name>.txt`` + optional ``<name>_distortion_lut.bin``) and projection.

Bayer patterns name the top-left 2x2 block row by row (``gbrg`` = G B / R G). OpenCV names its
Bayer codes by the *second* row's second and third pixels, so ``rggb`` is COLOR_BayerBG2RGB and
``gbrg`` is COLOR_BayerGR2RGB (a classic trap; the tests check colours survive a round trip).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from functools import cached_property, lru_cache
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import FormatError

from ._io import read_bytes, read_png, write_png

# camera directory -> (model name, Bayer pattern, extrinsics file stem)
CAMERAS: dict[str, tuple[str, str, str]] = {
    "stereo/centre": ("stereo_narrow_left", "gbrg", "stereo"),
    "mono_left": ("mono_left", "rggb", "mono_left"),
    "mono_right": ("mono_right", "rggb", "mono_right"),
    "mono_rear": ("mono_rear", "rggb", "mono_rear"),
}
# Native image sizes (width, height) by model-name prefix.
NATIVE_SIZE = {"stereo": (1280, 960), "mono": (1024, 1024)}

_DEMOSAIC = {
    "rggb": cv2.COLOR_BayerBG2RGB,
    "gbrg": cv2.COLOR_BayerGR2RGB,
    "grbg": cv2.COLOR_BayerGB2RGB,
    "bggr": cv2.COLOR_BayerRG2RGB,
}
_CHANNEL = {"r": 0, "g": 1, "b": 2}


def _check_pattern(pattern: str) -> str:
    p = str(pattern).lower()
    if p not in _DEMOSAIC:
        raise ValueError(f"unknown Bayer pattern {pattern!r} (one of {sorted(_DEMOSAIC)})")
    return p


def mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """RGB (H, W, 3) -> single-channel Bayer image in ``pattern`` (what the camera records)."""
    p = _check_pattern(pattern)
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"mosaic wants an (H, W, 3) RGB image, got {rgb.shape}")
    out = np.empty(rgb.shape[:2], dtype=rgb.dtype)
    for k, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        out[dy::2, dx::2] = rgb[dy::2, dx::2, _CHANNEL[p[k]]]
    return out


def demosaic(bayer: np.ndarray, pattern: str) -> np.ndarray:
    """Single-channel Bayer image -> RGB (H, W, 3) with OpenCV's bilinear demosaicing."""
    return cv2.cvtColor(bayer, _DEMOSAIC[_check_pattern(pattern)])


def load_image(path: str | os.PathLike, pattern: str | None) -> np.ndarray:
    """Read a camera PNG. Bayer (single-channel) images are demosaiced with ``pattern``;
    returns (H, W, 3) uint8 RGB. ``pattern=None`` accepts an already-colour PNG (returned as
    RGB) or returns a greyscale one as stored."""
    img = read_png(path, "camera image")
    if img.dtype != np.uint8:
        raise FormatError(path, f"camera image must be 8-bit, got {img.dtype}")
    if img.ndim == 2:
        if pattern is None:
            return img
        if img.shape[0] < 2 or img.shape[1] < 2:
            raise FormatError(path, f"Bayer image too small: {img.shape}")
        return demosaic(img, pattern)
    if img.ndim == 3 and img.shape[2] == 3 and pattern is None:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    raise FormatError(path, f"expected a single-channel Bayer PNG ({pattern}), got shape {img.shape}")


def save_bayer_image(path: str | os.PathLike, rgb: np.ndarray, pattern: str) -> Path:
    """Mosaic an RGB image into ``pattern`` and write it as the dataset's raw PNG (atomically)."""
    return write_png(path, mosaic(np.asarray(rgb, dtype=np.uint8), pattern))


# ---------------------------------------------------------------------------- models
def _native_size(name: str) -> tuple[int, int]:
    for prefix, size in NATIVE_SIZE.items():
        if name.startswith(prefix):
            return size
    raise KeyError(name)


def identity_lut(width: int, height: int) -> np.ndarray:
    """The look-up table of a distortion-free (pinhole) camera, (H*W, 2) float64: undistorted
    pixel (row i, column j) samples the distorted image at x = j, y = i. Pixel centres are at
    integer coordinates, as in the SDK (scipy map_coordinates; its MATLAB code adds 1 for
    interp2) and cv2.remap, so every pixel maps exactly onto itself."""
    w, h = int(width), int(height)
    if w < 1 or h < 1:
        raise ValueError(f"LUT size must be positive, got {w}x{h}")
    # built as the transpose of the (2, H*W) table the file holds, as _parse_lut keeps a read
    # one: the writer then needs no transposing copy, and no mgrid stack is built
    table = np.empty((2, h, w))
    table[0] = np.arange(w, dtype=np.float64)[None, :]
    table[1] = np.arange(h, dtype=np.float64)[:, None]
    return table.reshape(2, h * w).T


def _lut_is_identity(lut: np.ndarray, width: int, height: int) -> bool:
    """True when ``lut`` is exactly identity_lut(width, height) (bit for bit, no tolerance)."""
    lut = np.asarray(lut)
    if lut.shape != (width * height, 2):
        return False
    return bool((lut[:, 0].reshape(height, width) == np.arange(width, dtype=np.float64)[None, :]).all()
                and (lut[:, 1].reshape(height, width) == np.arange(height, dtype=np.float64)[:, None]).all())


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics + G_camera_image (image frame: x right, y down, z along the optical
    axis -> camera frame: x forward, y right, z down) + optional undistortion look-up table
    ``lut`` (H*W, 2) float64: for each undistorted pixel (row-major) the distorted (x, y)
    (pixel centres at integer coordinates; on disk the transpose, (2, H*W) float64)."""

    name: str
    fx: float
    fy: float
    cx: float
    cy: float
    G_camera_image: np.ndarray
    width: int
    height: int
    lut: np.ndarray | None = None

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    def project(self, points_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Project points (N, 3) in the camera frame as the SDK does.

        Returns uv (N, 2) float64 pixel coordinates (-1 where the point is not in front),
        depth (N,) along the optical axis, and valid (N,) = in front and 0.5 <= u <= W,
        0.5 <= v <= H. No occlusion test.
        """
        p = np.asarray(points_camera, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"project wants points (N, 3), got {p.shape}")
        G = np.asarray(self.G_camera_image, dtype=np.float64)
        Ginv = np.linalg.inv(G)
        xyz = p @ Ginv[:3, :3].T + Ginv[:3, 3]       # image frame
        z = xyz[:, 2]
        front = z > 0
        zs = np.where(front, z, 1.0)
        u = self.fx * xyz[:, 0] / zs + self.cx
        v = self.fy * xyz[:, 1] / zs + self.cy
        uv = np.stack([np.where(front, u, -1.0), np.where(front, v, -1.0)], axis=1)
        valid = front & (u >= 0.5) & (u <= self.width) & (v >= 0.5) & (v <= self.height)
        return uv, z, valid

    @cached_property
    def lut_is_identity(self) -> bool:
        """The table maps every pixel centre onto itself (the simulator's pinhole cameras).
        Computed once per model object (load_camera_model hands out one answer per file)."""
        return self.lut is not None and _lut_is_identity(self.lut, self.width, self.height)

    def undistort(self, image: np.ndarray, interpolation: str = "linear") -> np.ndarray:
        """Undistort with the look-up table (bilinear; ``"nearest"`` for label images).
        Without a table the image is already pinhole and is returned unchanged."""
        if self.lut is None:
            return image
        h, w = image.shape[:2]
        if (w, h) != (self.width, self.height):
            raise ValueError(f"{self.name}: image is {w}x{h} but the model is "
                             f"{self.width}x{self.height}")
        if self.lut_is_identity:
            # An exact identity table (what the simulator writes for its pinhole cameras):
            # remapping at integer pixel centres returns every pixel unchanged, bilinear and
            # nearest alike (tests/test_sim_distortion_lut.py checks the remap really is), so
            # skip it - identical output at no cost. Any other table, however close, is remapped.
            return image
        return self._remap(image, interpolation)

    def _remap(self, image: np.ndarray, interpolation: str) -> np.ndarray:
        h, w = image.shape[:2]
        mx = self.lut[:, 0].reshape(h, w).astype(np.float32)
        my = self.lut[:, 1].reshape(h, w).astype(np.float32)
        flag = cv2.INTER_NEAREST if interpolation == "nearest" else cv2.INTER_LINEAR
        return cv2.remap(image, mx, my, flag, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def scaled(self, factor: float) -> "CameraModel":
        """The model of the same camera at ``factor`` times the resolution, for images resized
        with OpenCV (pixel centres at integer coordinates, the grid's edges kept aligned):
        u' = (u + 0.5) * factor - 0.5, so fx' = fx * factor, cx' = (cx + 0.5) * factor - 0.5.
        A look-up table is resampled at the new pixel centres and its values mapped likewise."""
        f = float(factor)
        if f <= 0:
            raise ValueError(f"scale factor must be > 0, got {factor}")
        w, h = int(round(self.width * f)), int(round(self.height * f))
        lut = None
        if self.lut is not None and self.lut_is_identity:
            lut = identity_lut(w, h)      # exact (resampling would bend the clamped border)
        elif self.lut is not None:
            mx = self.lut[:, 0].reshape(self.height, self.width)
            my = self.lut[:, 1].reshape(self.height, self.width)
            mx = (cv2.resize(mx, (w, h), interpolation=cv2.INTER_LINEAR) + 0.5) * f - 0.5
            my = (cv2.resize(my, (w, h), interpolation=cv2.INTER_LINEAR) + 0.5) * f - 0.5
            lut = np.stack([mx.ravel(), my.ravel()], axis=1)
        return replace(self, fx=self.fx * f, fy=self.fy * f, cx=(self.cx + 0.5) * f - 0.5,
                       cy=(self.cy + 0.5) * f - 0.5, width=w, height=h, lut=lut)


def load_camera_model(models_dir: str | os.PathLike, name: str, width: int | None = None,
                      height: int | None = None) -> CameraModel:
    """Read ``models/<name>.txt`` (and ``<name>_distortion_lut.bin`` when present).

    ``name`` is a model name (``stereo_narrow_left``, ``mono_left``...) or a camera directory
    from CAMERAS (``stereo/centre``). width/height default to the camera's native size.
    """
    models_dir = Path(models_dir)
    if name in CAMERAS:
        name = CAMERAS[name][0]
    path = models_dir / f"{name}.txt"
    try:
        native = _native_size(name)
    except KeyError:
        raise FormatError(path, f"unknown camera model {name!r} (known: stereo_*, mono_*; "
                                f"camera directories {sorted(CAMERAS)})") from None
    text = read_bytes(path, "camera model").decode("utf-8", errors="replace")
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if len(lines) < 5:
        raise FormatError(path, f"camera model needs 5 lines (fx fy cx cy, then 4 rows of "
                                f"G_camera_image), found {len(lines)}")
    try:
        intr = [float(x) for x in lines[0].split()]
        G = np.array([[float(x) for x in ln.split()] for ln in lines[1:5]], dtype=np.float64)
    except ValueError as e:
        raise FormatError(path, f"camera model has a non-numeric value: {e}") from None
    if len(intr) != 4:
        raise FormatError(path, f"line 1 must be 'fx fy cx cy', got {len(intr)} values")
    if G.shape != (4, 4):
        raise FormatError(path, f"lines 2-5 must be a 4x4 matrix, got shape {G.shape}")
    w = int(width) if width is not None else native[0]
    h = int(height) if height is not None else native[1]
    lut, identity = None, False
    lut_path = models_dir / f"{name}_distortion_lut.bin"
    if lut_path.exists():
        lut, identity = _read_lut(lut_path, w, h)
    model = CameraModel(name=name, fx=intr[0], fy=intr[1], cx=intr[2], cy=intr[3],
                        G_camera_image=G, width=w, height=h, lut=lut)
    if lut is not None:
        model.__dict__["lut_is_identity"] = identity     # seed the cached_property (checked once per file)
    return model


def _read_lut(path: Path, w: int, h: int) -> tuple[np.ndarray, bool]:
    """The table of ``path`` as (H*W, 2) (read-only) and whether it is the identity; parsed and
    checked once per process per file version (stages load a camera's model for every image)."""
    try:
        st = os.stat(path)
    except OSError:                      # gone meanwhile: read_bytes names the problem
        return _parse_lut.__wrapped__(str(path), w, h, None)
    return _parse_lut(str(path), w, h, (st.st_size, st.st_mtime_ns, st.st_ino, st.st_dev))


@lru_cache(maxsize=8)
def _parse_lut(path: str, w: int, h: int, version) -> tuple[np.ndarray, bool]:
    data = read_bytes(path, "distortion look-up table")
    if len(data) != 2 * w * h * 8:
        raise FormatError(path, f"distortion LUT has {len(data)} bytes; a {w}x{h} image "
                                f"needs {2 * w * h * 8} (2 x H*W float64)")
    # the SDK: np.fromfile(path, np.double).reshape([2, H*W]).transpose(); kept as that
    # transposed view of the file's bytes (read-only): a copy to row-major cost ~0.1 s a camera
    # per process (16 MB of fresh pages), and every use reads a column (contiguous in the view)
    lut = np.frombuffer(data, dtype="<f8").reshape(2, w * h).T
    return lut, _lut_is_identity(lut, w, h)       # its columns are the file's rows: no copy


def save_distortion_lut(models_dir: str | os.PathLike, name: str, lut: np.ndarray) -> Path:
    """Write ``<name>_distortion_lut.bin`` as the dataset ships it: float64 little-endian,
    (2, H*W) - all distorted x (row-major over the undistorted pixels), then all y - so the
    SDK's ``np.fromfile(..., np.double).reshape([2, H*W]).transpose()`` gives ``lut`` back."""
    from ._io import atomic_write_bytes

    lut = np.asarray(lut, dtype="<f8")
    if lut.ndim != 2 or lut.shape[1] != 2:
        raise ValueError(f"a distortion LUT is (H*W, 2), got {lut.shape}")
    if not np.isfinite(lut).all():
        raise ValueError(f"{name}: distortion LUT holds non-finite values")
    return atomic_write_bytes(Path(models_dir) / f"{name}_distortion_lut.bin",
                              np.ascontiguousarray(lut.T).tobytes())


def save_camera_model(models_dir: str | os.PathLike, model: CameraModel) -> Path:
    """Write ``<name>.txt`` (and the LUT when the model has one) in the dataset's format."""
    from ._io import atomic_write_text

    models_dir = Path(models_dir)
    # repr: the shortest text that reads back to the same float (exact round trips)
    lines = [" ".join(repr(float(v)) for v in (model.fx, model.fy, model.cx, model.cy))]
    lines += [" ".join(repr(float(v)) for v in row) for row in np.asarray(model.G_camera_image)]
    out = atomic_write_text(models_dir / f"{model.name}.txt", "\n".join(lines) + "\n")
    if model.lut is not None:
        if np.asarray(model.lut).shape != (model.width * model.height, 2):
            raise ValueError(f"{model.name}: LUT is {np.asarray(model.lut).shape}, the model "
                             f"{model.width}x{model.height} needs ({model.width * model.height}, 2)")
        save_distortion_lut(models_dir, model.name, model.lut)
    return out
