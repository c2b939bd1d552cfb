"""Reading a user's depth images, masks and intrinsics for the command lines."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from render.preprocess import depth_dtype_problem

#: The most pixels an input image may have (PIL's own decompression-bomb limit, 8 bytes a pixel
#: of float64 is 0.7 GB): a depth camera's image has a few million.
MAX_IMAGE_PIXELS = 89_478_485


class InputFileError(ValueError):
    """An input image that cannot be read; the message names the file and the fix."""


def _too_large(path: Path, what: str, pixels: int | str) -> InputFileError:
    return InputFileError(
        f"{what} file {path} holds {pixels} pixels, more than the {MAX_IMAGE_PIXELS:,} an input "
        "image may have: pass the depth camera's image at its own resolution"
    )


def _read_npy(path: Path, what: str) -> np.ndarray:
    """The array of a ``.npy`` file, its size checked from the header before it is read."""
    with path.open("rb") as f:
        version = np.lib.format.read_magic(f)
        read_header = (
            np.lib.format.read_array_header_1_0
            if version == (1, 0)
            else np.lib.format.read_array_header_2_0
        )
        shape, _, _ = read_header(f)
    size = int(np.prod(shape, dtype=object))
    if size > MAX_IMAGE_PIXELS:
        raise _too_large(path, what, f"{size:,}")
    return np.load(path, allow_pickle=False)


def _read_png(path: Path, what: str) -> np.ndarray:
    """The pixels of a PNG; one over :data:`MAX_IMAGE_PIXELS` is refused before it is decoded
    (by its IHDR chunk's width and height, else by PIL's decompression-bomb check)."""
    from PIL import Image

    with path.open("rb") as f:
        head = f.read(24)
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
        if width * height > MAX_IMAGE_PIXELS:
            raise _too_large(path, what, f"{width} x {height}")
    with warnings.catch_warnings():
        warnings.simplefilter("error", Image.DecompressionBombWarning)
        try:
            with Image.open(path) as image:
                return np.asarray(image)
        except (Image.DecompressionBombError, Image.DecompressionBombWarning) as error:
            raise InputFileError(
                f"{what} file {path} is too large for an input image ({error}): pass the depth "
                "camera's image at its own resolution"
            ) from None


def read_image(path: str | Path, what: str) -> np.ndarray:
    """(H, W) array of a ``.npy`` or ``.png`` file; ``what`` ("depth" or "mask") names it in
    errors. A depth must be real-valued (float metres or integer millimetres).

    Raises:
        InputFileError: a missing, unreadable, oversized or wrongly shaped file, or a depth of
            booleans, complex numbers or other non-real values.
    """
    if not isinstance(path, str | Path) or not str(path):
        raise InputFileError(f"{what} file must be a path (a string), got {path!r}")
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"{what} file {path} does not exist")
    try:
        if path.suffix.lower() == ".npy":
            image = _read_npy(path, what)
        elif path.suffix.lower() == ".png":
            image = _read_png(path, what)
        else:
            raise InputFileError(f"{what} file {path}: use .npy or .png")
    except InputFileError:
        raise
    except (OSError, ValueError, SyntaxError, EOFError, MemoryError) as error:
        # PIL reports some broken PNG chunks as SyntaxError, a truncated stream as EOFError.
        raise InputFileError(f"{what} file {path} cannot be read: {error}") from None
    if image.ndim == 3 and what == "mask":
        image = image[..., 0]
    if image.ndim != 2:
        raise InputFileError(f"{what} file {path} holds a {image.shape} array; need (H, W)")
    if what == "depth":
        problem = depth_dtype_problem(image.dtype)
        if problem is not None:
            raise InputFileError(f"{what} file {path} {problem}")
    return image


def parse_intrinsics(text: str) -> np.ndarray:
    """(3, 3) pinhole matrix of ``--intrinsics fx,fy,cx,cy`` (pixels); the values are checked
    against the image by ``render.preprocess.check_intrinsics``."""
    try:
        fx, fy, cx, cy = (float(x) for x in text.split(","))
    except ValueError:
        raise InputFileError(
            f"--intrinsics must be four numbers fx,fy,cx,cy (pixels), got {text!r}"
        ) from None
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
