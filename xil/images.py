"""Camera frames as encoded images (JPEG, PNG): the one place that encodes and decodes them.

An encoded frame travels as its file bytes with the decoded image's shape and dtype declared
beside them (``xil.v1.Tensor.encoding``, openpi's msgpack map :data:`IMAGE`, an Open Inference
Protocol ``BYTES`` input; docs/wire.md). Only ``uint8`` images of shape (H, W, 3) (RGB) or
(H, W, 1) (grayscale) can be encoded.

Decoding is strict and refuses before it allocates: the declared shape is checked against the
receiver's element limit, then the file's own header (width, height, channels, bit depth) is
read and must equal the declared shape, so a small file whose header declares 60000 x 60000
pixels (a decompression bomb) costs a header read, not gigabytes. A truncated or corrupt file,
an unknown encoding or a dtype other than uint8 raise :class:`~xil.tensors.TensorError` naming
what was declared and what the file says; a declared shape beyond the limit raises
:class:`~xil.tensors.TensorTooLarge`.

Libraries (``benchmarks.images`` measured them): JPEG through simplejpeg (libjpeg-turbo in its
wheel: no system library; a header reader; strict decoding that refuses a file cut short),
PNG through Pillow. Both are imported on first use, so a client that sends raw frames needs
neither.
"""

from __future__ import annotations

import io
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from xil.tensors import TensorError, check_shape

RAW = ""
JPEG = "jpeg"
PNG = "png"
ENCODINGS = (JPEG, PNG)
DTYPE = "uint8"  # the only dtype an encoded frame decodes to
CHANNELS = (1, 3)  # grayscale, RGB
DEFAULT_QUALITY = 90
PNG_LEVEL = 1  # zlib level of the PNG files clients send (lossless whatever the level)
MAX_ECHO = 32  # characters of a refused encoding quoted back

# openpi's msgpack layout tags an array {b"__ndarray__": True, ...}; an encoded frame is a map
# of its own tag, so openpi's own unpacker passes it through as a plain map rather than
# building a wrong array from file bytes (xil.msgpack_arrays).
IMAGE = b"__image__"

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3}  # IHDR colour type -> channels: greyscale, truecolour
_PNG_COLOUR_NAMES = {3: "palette", 4: "greyscale + alpha", 6: "RGBA"}
_JPEG_CHANNELS = {"Gray": 1, "YCbCr": 3, "RGB": 3}  # simplejpeg's header colour spaces


@dataclass(frozen=True)
class EncodedImage:
    """One encoded frame as declared: the file's bytes, its encoding and the decoded image's
    dtype and shape, not yet decoded (nor checked, when it was just received: :meth:`decode`
    checks it first, naming the frame ``name``)."""

    encoding: str
    shape: tuple[int, ...]
    data: bytes
    dtype: str = DTYPE

    def decode(self, name: str = "image", max_elements: int = 1 << 26) -> np.ndarray:
        """The (H, W, C) uint8 pixels, or the refusal (:func:`check`); a corrupt or truncated
        file raises TensorError."""
        return _decode(
            check(self.encoding, self.dtype, self.shape, self.data, name, max_elements), name
        )


def _echo(value: object) -> str:
    text = repr(value)
    return text if len(text) <= MAX_ECHO else f"{text[:MAX_ECHO]}... ({len(text)} characters)"


def declared(
    encoding: str, dtype: str, shape: tuple[int, ...], name: str, max_elements: int
) -> tuple[int, int, int]:
    """The declared shape of an encoded frame, or a refusal of the declaration alone (the
    encoding, the dtype, the shape, the element limit: TensorTooLarge), before any byte of
    the file is looked at."""
    if encoding not in ENCODINGS:
        raise TensorError(
            f"{name}: unknown encoding {_echo(encoding)}; supported: {', '.join(ENCODINGS)} "
            "(or empty for raw bytes)"
        )
    if dtype != DTYPE:
        raise TensorError(
            f"{name}: a {encoding} image decodes to uint8, but dtype {_echo(dtype)} is declared"
        )
    check_shape(shape, name, max_elements)
    if len(shape) != 3 or shape[2] not in CHANNELS or min(shape) < 1:
        raise TensorError(
            f"{name}: a {encoding} image is (height, width, channels) with 1 or 3 channels "
            f"and at least one pixel; shape {list(shape)} is declared"
        )
    return shape[0], shape[1], shape[2]


def sniff(data: bytes) -> str | None:
    """The encoding a file's signature names (``jpeg``, ``png``), None for neither: for a
    wire that carries files without naming their encoding (an OIP ``BYTES`` input)."""
    if data[:3] == b"\xff\xd8\xff":
        return JPEG
    if data[:8] == _PNG_SIGNATURE:
        return PNG
    return None


def header(encoding: str, data: bytes, name: str = "image") -> tuple[int, int, int]:
    """(height, width, channels) from the file's header, reading nothing else; a file whose
    header is not a readable JPEG / PNG header of 8-bit grey or RGB raises TensorError."""
    if encoding == PNG:
        return _png_header(data, name)
    return _jpeg_header(data, name)


def _png_header(data: bytes, name: str) -> tuple[int, int, int]:
    # The signature, then IHDR, which the PNG specification places first: length 13, type,
    # width, height (big-endian uint32), bit depth, colour type.
    if len(data) < 33 or data[:8] != _PNG_SIGNATURE or data[12:16] != b"IHDR":
        raise TensorError(f"{name}: not a PNG file (no PNG signature and IHDR header)")
    width, height, depth, colour = struct.unpack(">IIBB", data[16:26])
    if depth != 8:
        raise TensorError(f"{name}: the PNG header says {depth}-bit samples; send 8-bit (uint8)")
    channels = _PNG_CHANNELS.get(colour)
    if channels is None:
        kind = _PNG_COLOUR_NAMES.get(colour, f"colour type {colour}")
        raise TensorError(f"{name}: the PNG header says {kind} pixels; send greyscale or RGB")
    return height, width, channels


def _jpeg_header(data: bytes, name: str) -> tuple[int, int, int]:
    simplejpeg = _simplejpeg()
    try:
        height, width, colourspace, _ = simplejpeg.decode_jpeg_header(data)
    except ValueError as err:
        raise TensorError(f"{name}: not a readable JPEG header ({err})") from None
    channels = _JPEG_CHANNELS.get(colourspace)
    if channels is None:
        raise TensorError(f"{name}: the JPEG header says {colourspace} pixels; send grey or RGB")
    return height, width, channels


def check(
    encoding: str,
    dtype: str,
    shape: tuple[int, ...],
    data: bytes,
    name: str = "image",
    max_elements: int = 1 << 26,
) -> EncodedImage:
    """An encoded frame whose declaration and header agree (nothing decoded yet), or the
    refusal naming what was declared and what the header says."""
    frame = declared(encoding, dtype, shape, name, max_elements)
    found = header(encoding, data, name)
    if found != frame:
        h, w, c = found
        raise TensorError(
            f"{name}: the {encoding} header says {h}x{w}x{c} (height x width x channels), "
            f"but shape {list(frame)} is declared"
        )
    return EncodedImage(encoding, frame, data, dtype)


def _decode(image: EncodedImage, name: str) -> np.ndarray:
    channels = image.shape[2]
    try:
        if image.encoding == JPEG:
            pixels = _simplejpeg().decode_jpeg(
                image.data, colorspace="GRAY" if channels == 1 else "RGB", strict=True
            )
        else:
            pil = _pillow()
            with pil.open(io.BytesIO(image.data), formats=["PNG"]) as png:
                if png.mode not in ("L", "RGB"):  # the header read above says it cannot be
                    raise TensorError(f"{name}: PNG pixels of mode {png.mode}")
                pixels = np.asarray(png)
    except TensorError:
        raise
    except Exception as err:  # each library's own error of a corrupt or truncated file
        raise TensorError(
            f"{name}: the {image.encoding} data does not decode ({type(err).__name__}: {err})"
        ) from None
    pixels = pixels[..., None] if pixels.ndim == 2 else pixels
    if pixels.shape != image.shape or pixels.dtype != np.uint8:
        raise TensorError(
            f"{name}: the {image.encoding} data decoded to {pixels.dtype.name} "
            f"{list(pixels.shape)}, not the declared {list(image.shape)}"
        )
    return pixels


# --------------------------------------------------------------------------- encoding


def encodable(dtype: np.dtype, shape: tuple[int, ...]) -> bool:
    """Whether a frame of this dtype and shape can be sent encoded (uint8 (H, W, 1 or 3))."""
    return dtype == np.uint8 and len(shape) == 3 and shape[2] in CHANNELS and min(shape) > 0


def encode(array: np.ndarray, encoding: str, quality: int = DEFAULT_QUALITY) -> EncodedImage:
    """``array`` (uint8 (H, W, 1 or 3)) as an ``encoding`` file; ``quality`` (1-100) for JPEG,
    whose chroma is kept at full resolution (4:4:4)."""
    array = np.ascontiguousarray(array)
    frame = declared(encoding, array.dtype.name, array.shape, "image", array.size)
    if encoding == JPEG:
        if not 1 <= quality <= 100:
            raise ValueError(f"JPEG quality {quality} is outside 1..100")
        gray = frame[2] == 1
        data = _simplejpeg().encode_jpeg(
            array,
            quality=quality,
            colorspace="GRAY" if gray else "RGB",
            colorsubsampling="Gray" if gray else "444",
        )
    else:
        buffer = io.BytesIO()
        pixels = _pillow().fromarray(array[..., 0] if frame[2] == 1 else array)
        # zlib level 1, not Pillow's default 6: a 128 px Lift camera frame took 16.6 kB
        # instead of 14.5 kB and encoded 2.7x faster; the encoder runs on the robot, each step.
        pixels.save(buffer, format="PNG", compress_level=PNG_LEVEL)
        data = buffer.getvalue()
    return EncodedImage(encoding, frame, bytes(data))


@dataclass(frozen=True)
class ImageEncoding:
    """How a client sends camera frames: raw (``""``), ``png``, or ``jpeg`` at ``quality``.
    Written ``raw``, ``png``, ``jpeg`` or ``jpeg:Q`` (:meth:`parse`, :attr:`spec`)."""

    encoding: str = RAW
    quality: int = DEFAULT_QUALITY

    def __post_init__(self) -> None:
        if self.encoding not in (RAW, *ENCODINGS):
            raise ValueError(
                f"image encoding {self.encoding!r}: expected raw, {', '.join(ENCODINGS)}"
            )
        if not 1 <= self.quality <= 100:
            raise ValueError(f"JPEG quality {self.quality} is outside 1..100")

    @classmethod
    def parse(cls, text: str) -> ImageEncoding:
        """``raw`` (or empty), ``png``, ``jpeg`` (quality 90) or ``jpeg:Q``."""
        name, _, quality = text.strip().lower().partition(":")
        name = RAW if name == "raw" else name
        if quality and name != JPEG:
            raise ValueError(f"image encoding {text!r}: only jpeg takes a quality (jpeg:Q)")
        try:
            return cls(name, int(quality) if quality else DEFAULT_QUALITY)
        except ValueError as err:
            raise ValueError(f"image encoding {text!r}: {err}") from None

    @classmethod
    def of(cls, value: str | ImageEncoding) -> ImageEncoding:
        """``value`` itself, or the encoding its text names (:meth:`parse`)."""
        return value if isinstance(value, ImageEncoding) else cls.parse(value)

    @property
    def spec(self) -> str:
        """The text :meth:`parse` reads back: ``""`` (raw), ``png`` or ``jpeg:Q``."""
        return f"{JPEG}:{self.quality}" if self.encoding == JPEG else self.encoding

    def __bool__(self) -> bool:
        return self.encoding != RAW

    def encode(self, array: np.ndarray) -> EncodedImage:
        return encode(array, self.encoding, self.quality)


# --------------------------------------------------------------------------- libraries


def _simplejpeg() -> Any:
    try:
        import simplejpeg
    except ImportError:  # pragma: no cover - a base dependency (pyproject.toml)
        raise TensorError("JPEG frames need simplejpeg: pip install simplejpeg") from None
    return simplejpeg


def _pillow() -> Any:
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - a base dependency (pyproject.toml)
        raise TensorError("PNG frames need Pillow: pip install pillow") from None
    return Image
