"""The ``POST /detect`` form: multipart parts to checked frames, before any inference.

:func:`read_detect_request` (on the event loop, cheap) parses the multipart body under the
limits, reads every image's header (format and size, without decoding the pixels), parses the
``cameras`` JSON and runs the scene contract's validators (``runtime.scene.validate_*``) on
every camera, then the app's own rules (:class:`~service.contract.DetectContract`: limits,
labels, reach), so that a bad request is refused before it takes an inference slot. The
OpenAPI document publishes the same rules (:mod:`service.openapi`).
:func:`build_scene` (in the inference thread) decodes the pixels the way
``runtime.scene.read_color`` does and assembles the validated frames into the Scene that
``Detector.detect`` takes.

Errors are :class:`~service.problems.InvalidInput` (422, naming the frame and the field) and
:class:`~service.problems.LimitExceeded` (413, naming the limit).
"""

from __future__ import annotations

import io
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from starlette.datastructures import FormData, UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser
from starlette.requests import Request

from runtime.preprocess import map_frames
from runtime.scene import (
    Box2D,
    Frame,
    Scene,
    SceneError,
    SkippedFrame,
    decode_color,
    validate_boxes2d,
    validate_image,
    validate_intrinsics,
    validate_pose,
)
from service.contract import (
    BOX_KEYS,
    CAMERA_KEYS,
    DETECT_FORM_FIELDS,
    IMAGE_FORMATS,
    MAX_FORM_FIELDS,
    MAX_FRAMES_MAX,
    SEED_MAX,
    DetectContract,
    ModelReach,
)
from service.limits import ServiceSettings
from service.problems import (
    InvalidInput,
    LimitExceeded,
    MalformedRequest,
    UnsupportedMediaType,
    invalid_input_from_scene_error,
)


@dataclass(frozen=True)
class DetectOptions:
    """The optional form fields. None: the bundle's default."""

    score_threshold: float | None = None
    max_frames: int | None = None
    return_points: bool = False
    use_2d_boxes: bool = True
    seed: int = 0
    meshes: bool = False
    refine: bool = True


@dataclass(frozen=True)
class ImagePart:
    """One uploaded image, header read: size (width, height) pixels, format JPEG or PNG."""

    index: int
    filename: str | None
    data: bytes
    size: tuple[int, int]
    format: str


def check_reach(K: np.ndarray, pose: np.ndarray, size: tuple[int, int], reach: ModelReach,
                index: int) -> None:
    """Refuse a camera whose frustum, out to the model's largest depth, leaves the voxel
    grid (:meth:`ModelReach.problem`).

    K: (3, 3) pixels of the image of ``size`` = (width, height); pose: (4, 4) camera-to-world.
    """
    why = reach.problem(K, size, pose)
    if why is not None:
        raise InvalidInput(f"frame {index}: {why}", frame=index, field="pose")


@dataclass(frozen=True)
class DetectRequest:
    """A checked ``POST /detect``: images and cameras in frame order (equal counts), the
    warnings of the frames that will be skipped (NaN/inf poses), and the options."""

    images: tuple[ImagePart, ...]
    cameras: tuple[Mapping[str, Any], ...]
    skipped: tuple[str, ...]
    options: DetectOptions


async def read_detect_request(request: Request, contract: DetectContract) -> DetectRequest:
    """Parse and check the multipart body of ``POST /detect`` (see module doc) under the
    app's ``contract``: its limits, its model's labels, and its reach (cameras whose points
    would leave the voxel grid are refused)."""
    form = await _parse_form(request, contract.settings)
    try:
        return await _check_form(form, contract)
    finally:
        await form.close()


def _multipart_problem(exc: MultiPartException, settings: ServiceSettings) -> Exception:
    message = exc.message
    if message.startswith("Too many files"):
        return LimitExceeded(f"more than {settings.max_frames} images (max_frames="
                             f"{settings.max_frames})", limit="max_frames",
                             limit_value=settings.max_frames)
    if message.startswith("Too many fields"):
        return LimitExceeded(f"more than {MAX_FORM_FIELDS} form fields; the form has "
                             f"{', '.join(DETECT_FORM_FIELDS)}", limit="max_form_fields",
                             limit_value=MAX_FORM_FIELDS)
    if "exceeded maximum size" in message:
        return LimitExceeded(f"a form field (cameras) exceeds max_cameras_bytes="
                             f"{settings.max_cameras_bytes}", limit="max_cameras_bytes",
                             limit_value=settings.max_cameras_bytes)
    return MalformedRequest(f"cannot parse the multipart/form-data body: {message}")


async def _parse_form(request: Request, settings: ServiceSettings) -> FormData:
    content_type = request.headers.get("content-type", "")
    if content_type.split(";")[0].strip().lower() != "multipart/form-data":
        raise UnsupportedMediaType(
            f"POST /detect takes multipart/form-data (image files 'frames' and a JSON part "
            f"'cameras'), got Content-Type {content_type or 'none'!r}")
    parser = MultiPartParser(request.headers, request.stream(),
                             max_files=settings.max_frames + 1, max_fields=MAX_FORM_FIELDS,
                             max_part_size=settings.max_cameras_bytes)
    try:
        return await parser.parse()
    except MultiPartException as exc:
        raise _multipart_problem(exc, settings) from None


def _single(form: FormData, name: str) -> str | UploadFile | None:
    values = form.getlist(name)
    if len(values) > 1:
        raise InvalidInput(f"form field {name!r} is given {len(values)} times; give it once",
                           field=name)
    return values[0] if values else None


def _text(form: FormData, name: str) -> str | None:
    value = _single(form, name)
    if isinstance(value, UploadFile):
        raise InvalidInput(f"form field {name!r} must be a plain field, not a file",
                           field=name)
    return value


_TRUE = {"true", "1", "yes", "on"}
_FALSE = {"false", "0", "no", "off"}
_INT = re.compile(r"^\+?\d{1,19}$")


def _bool_option(form: FormData, name: str, default: bool) -> bool:
    value = _text(form, name)
    if value is None:
        return default
    v = value.strip().lower()
    if v in _TRUE:
        return True
    if v in _FALSE:
        return False
    raise InvalidInput(f"{name} must be true or false, got {value[:40]!r}", field=name)


def _int_option(form: FormData, name: str, minimum: int, maximum: int) -> int | None:
    value = _text(form, name)
    if value is None:
        return None
    if not _INT.match(value.strip()) or not minimum <= int(value) <= maximum:
        raise InvalidInput(f"{name} must be an integer in [{minimum}, {maximum}], got "
                           f"{value[:40]!r}", field=name)
    return int(value)


def _options(form: FormData) -> DetectOptions:
    threshold = _text(form, "score_threshold")
    score: float | None = None
    if threshold is not None:
        try:
            score = float(threshold)
        except ValueError:
            score = math.nan
        if not 0.0 <= score <= 1.0:  # also refuses NaN
            raise InvalidInput(f"score_threshold must be a number in [0, 1], got "
                               f"{threshold[:40]!r}", field="score_threshold")
    seed = _int_option(form, "seed", 0, SEED_MAX)
    return DetectOptions(
        score_threshold=score,
        max_frames=_int_option(form, "max_frames", 1, MAX_FRAMES_MAX),
        return_points=_bool_option(form, "return_points", False),
        use_2d_boxes=_bool_option(form, "use_2d_boxes", True),
        seed=0 if seed is None else seed,
        meshes=_bool_option(form, "meshes", False),
        refine=_bool_option(form, "refine", True),
    )


def image_header(data: bytes, index: int, settings: ServiceSettings) -> tuple[tuple[int, int],
                                                                              str]:
    """(width, height) and format ("JPEG" / "PNG") of an uploaded image from its header,
    checked against ``max_image_pixels``; the pixels are not decoded."""
    from PIL import Image

    where = f"frame {index}"
    if not data:
        raise InvalidInput(f"{where}: the image file is empty", frame=index, field="image")
    try:
        # (no warnings.catch_warnings here: it is process-global and would race with the
        # inference threads; PIL warns past ~89 Mpx only when max_image_pixels allows that)
        with Image.open(io.BytesIO(data)) as im:
            fmt = str(im.format)
            width, height = int(im.size[0]), int(im.size[1])
    except Image.DecompressionBombError:
        raise LimitExceeded(f"{where}: the image header claims more pixels than "
                            f"max_image_pixels={settings.max_image_pixels}",
                            limit="max_image_pixels", limit_value=settings.max_image_pixels,
                            frame=index) from None
    except Exception:  # noqa: BLE001 - PIL raises many kinds on hostile bytes
        raise InvalidInput(f"{where}: cannot read the image header (not a JPEG or PNG, or "
                           "corrupt)", frame=index, field="image") from None
    if fmt not in IMAGE_FORMATS:
        raise InvalidInput(f"{where}: image format {fmt} is not accepted (JPEG or PNG)",
                           frame=index, field="image")
    pixels = width * height
    if pixels > settings.max_image_pixels:
        raise LimitExceeded(f"{where}: image of {width}x{height} = {pixels} pixels exceeds "
                            f"max_image_pixels={settings.max_image_pixels}",
                            limit="max_image_pixels", limit_value=settings.max_image_pixels,
                            actual=pixels, frame=index)
    return (width, height), IMAGE_FORMATS[fmt]


async def _read_images(form: FormData, settings: ServiceSettings) -> tuple[ImagePart, ...]:
    parts = form.getlist("frames")
    if not parts:
        raise InvalidInput("no images: send each frame as a file part named 'frames'",
                           field="frames")
    if len(parts) > settings.max_frames:
        raise LimitExceeded(f"{len(parts)} images exceed max_frames={settings.max_frames}",
                            limit="max_frames", limit_value=settings.max_frames,
                            actual=len(parts))
    images = []
    total_pixels = 0
    for i, part in enumerate(parts):
        if not isinstance(part, UploadFile):
            raise InvalidInput(f"frame {i}: 'frames' part {i} must be an image file, not a "
                               "plain field", frame=i, field="image")
        if part.size is not None and part.size > settings.max_file_bytes:
            raise LimitExceeded(f"frame {i}: image file of {part.size} bytes exceeds "
                                f"max_file_bytes={settings.max_file_bytes}",
                                limit="max_file_bytes", limit_value=settings.max_file_bytes,
                                actual=part.size, frame=i)
        data = await part.read()
        if len(data) > settings.max_file_bytes:
            raise LimitExceeded(f"frame {i}: image file of {len(data)} bytes exceeds "
                                f"max_file_bytes={settings.max_file_bytes}",
                                limit="max_file_bytes", limit_value=settings.max_file_bytes,
                                actual=len(data), frame=i)
        size, fmt = image_header(data, i, settings)
        total_pixels += size[0] * size[1]
        if total_pixels > settings.max_total_pixels:
            raise LimitExceeded(f"the images up to frame {i} hold {total_pixels} pixels, over "
                                f"max_total_pixels={settings.max_total_pixels}",
                                limit="max_total_pixels",
                                limit_value=settings.max_total_pixels, actual=total_pixels,
                                frame=i)
        images.append(ImagePart(i, part.filename, data, size, fmt))
    return tuple(images)


async def _cameras_json(form: FormData, settings: ServiceSettings) -> Any:
    value = _single(form, "cameras")
    if value is None:
        raise InvalidInput("missing the 'cameras' part: a JSON list with one {K, pose, "
                           "boxes2d?} per image, in image order", field="cameras")
    if isinstance(value, UploadFile):
        if value.size is not None and value.size > settings.max_cameras_bytes:
            raise LimitExceeded(f"cameras part of {value.size} bytes exceeds "
                                f"max_cameras_bytes={settings.max_cameras_bytes}",
                                limit="max_cameras_bytes",
                                limit_value=settings.max_cameras_bytes, actual=value.size)
        raw = await value.read()
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError:
            raise InvalidInput("cameras: not UTF-8 text", field="cameras") from None
    else:
        text = value
    if len(text) > settings.max_cameras_bytes:
        raise LimitExceeded(f"cameras part of {len(text)} characters exceeds "
                            f"max_cameras_bytes={settings.max_cameras_bytes}",
                            limit="max_cameras_bytes", limit_value=settings.max_cameras_bytes,
                            actual=len(text))
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidInput(f"cameras: invalid JSON ({exc.msg} at line {exc.lineno} column "
                           f"{exc.colno})", field="cameras") from None
    except RecursionError:
        raise InvalidInput("cameras: JSON nested too deeply", field="cameras") from None


def skip_reason(index: int) -> str:
    """Why a frame whose pose holds NaN or inf is left out (the words of Detector.detect)."""
    return f"frame {index}.pose holds NaN or inf; frame skipped"


_SHAPES = {"K": "a 3x3 or 4x4 matrix of numbers", "pose": "a 4x4 matrix of numbers",
           "boxes2d": "a list of {label, bbox, score?} with a string label and numbers"}


def _validated(fn: Any, value: Any, where: str, index: int, field: str, *args: Any) -> Any:
    """Run a runtime.scene validator; its SceneError (or a value numpy cannot read, such as
    a ragged matrix) becomes InvalidInput naming the frame and field."""
    try:
        return fn(value, *args, where) if args else fn(value, where)
    except SceneError as exc:
        raise invalid_input_from_scene_error(exc) from None
    except (TypeError, ValueError, OverflowError, RecursionError):
        raise InvalidInput(f"{where}: must be {_SHAPES[field]}", frame=index,
                           field=field) from None


def check_box_contract(boxes: list[Any], checked: tuple[Box2D, ...], contract: DetectContract,
                       index: int) -> None:
    """Refuse the 2D boxes of frame ``index`` (JSON ``boxes`` that the scene validator
    ``checked``) that the scene contract lets through and this service does not: keys other
    than :data:`~service.contract.BOX_KEYS`, and labels the served model does not know."""
    for j, (item, box) in enumerate(zip(boxes, checked)):
        where = f"frame {index}.boxes2d[{j}]"
        unknown = sorted(str(k) for k in item if k not in BOX_KEYS)
        if unknown:
            raise InvalidInput(f"{where}: unknown key(s) {unknown}; expected {list(BOX_KEYS)}",
                               frame=index, field="boxes2d")
        if box.label not in contract.labels:
            raise InvalidInput(f"{where}: label {box.label!r} is not one of the served model's "
                               f"classes ({', '.join(contract.labels) or 'none'})",
                               frame=index, field="boxes2d")


def check_cameras(data: Any, images: tuple[ImagePart, ...], contract: DetectContract
                  ) -> tuple[tuple[Mapping[str, Any], ...], tuple[str, ...]]:
    """Check the cameras JSON against the images with the scene validators, in the order
    ``Detector.detect`` checks a frame (K, pose, then boxes2d of a finite-pose frame), and
    against ``contract`` (limits, reach, the 2D-box labels and keys). Returns the cameras
    and the warnings of the frames whose pose holds NaN or inf."""
    settings, reach = contract.settings, contract.reach
    if not isinstance(data, list):
        raise InvalidInput(f"cameras must be a JSON list (one camera per image), got "
                           f"{type(data).__name__}", field="cameras")
    if len(data) != len(images):
        raise InvalidInput(f"cameras lists {len(data)} camera(s) but {len(images)} image(s) "
                           "were sent; give one camera per image, in image order",
                           field="cameras")
    skipped: list[str] = []
    total_boxes = 0
    for i, (cam, image) in enumerate(zip(data, images)):
        where = f"frame {i}"
        if not isinstance(cam, dict):
            raise InvalidInput(f"{where}: camera must be an object with K and pose, got "
                               f"{type(cam).__name__}", frame=i, field="cameras")
        unknown = sorted(str(k) for k in cam if k not in CAMERA_KEYS)
        if unknown:
            raise InvalidInput(f"{where}: unknown camera key(s) {unknown}; expected "
                               f"{list(CAMERA_KEYS)}", frame=i, field=unknown[0])
        for key in ("K", "pose"):
            if key not in cam:
                raise InvalidInput(f"{where}: missing '{key}'", frame=i, field=key)
        K = _validated(validate_intrinsics, cam["K"], f"{where}.K", i, "K")
        pose = _validated(validate_pose, cam["pose"], f"{where}.pose", i, "pose")
        boxes = cam.get("boxes2d")
        if boxes is not None and isinstance(boxes, list):
            if len(boxes) > settings.max_boxes_per_frame:
                raise LimitExceeded(f"{where}: {len(boxes)} 2D boxes exceed "
                                    f"max_boxes_per_frame={settings.max_boxes_per_frame}",
                                    limit="max_boxes_per_frame",
                                    limit_value=settings.max_boxes_per_frame,
                                    actual=len(boxes), frame=i)
            total_boxes += len(boxes)
            if total_boxes > settings.max_boxes_total:
                raise LimitExceeded(f"the frames up to {i} hold {total_boxes} 2D boxes, over "
                                    f"max_boxes_total={settings.max_boxes_total}",
                                    limit="max_boxes_total",
                                    limit_value=settings.max_boxes_total, actual=total_boxes,
                                    frame=i)
        if pose is None:
            skipped.append(skip_reason(i))
            continue
        if reach is not None:
            check_reach(K, pose, image.size, reach, i)
        if boxes is not None:
            checked = _validated(validate_boxes2d, boxes, f"{where}.boxes2d", i, "boxes2d",
                                 image.size)
            check_box_contract(boxes, checked, contract, i)
    if len(skipped) == len(images):
        raise InvalidInput(f"no valid frame left: all {len(images)} poses hold NaN or inf",
                           field="pose")
    return tuple(data), tuple(skipped)


async def _check_form(form: FormData, contract: DetectContract) -> DetectRequest:
    unknown = sorted(k for k in form.keys() if k not in DETECT_FORM_FIELDS)
    if unknown:
        raise InvalidInput(f"unknown form field(s) {unknown}; the form has "
                           f"{', '.join(DETECT_FORM_FIELDS)}", field=unknown[0])
    settings = contract.settings
    options = _options(form)
    images = await _read_images(form, settings)
    cameras, skipped = check_cameras(await _cameras_json(form, settings), images, contract)
    return DetectRequest(images=images, cameras=cameras, skipped=skipped, options=options)


def decode_image(part: ImagePart) -> np.ndarray:
    """The pixels of an uploaded image as (H, W, 3) uint8 RGB, decoded as
    ``runtime.scene.read_color`` decodes a file (``runtime.scene.decode_color``)."""
    img = decode_color(np.frombuffer(part.data, dtype=np.uint8))
    if img is None:
        raise InvalidInput(f"frame {part.index}: cannot decode the {part.format} image "
                           "(truncated or corrupt)", frame=part.index, field="image")
    return img


def _decoded_or_error(part: ImagePart) -> np.ndarray | InvalidInput:
    try:
        return decode_image(part)
    except InvalidInput as exc:
        return exc


def build_scene(req: DetectRequest) -> Scene:
    """The frames of a checked request as a :class:`~runtime.scene.Scene` for
    ``Detector.detect``: images decoded, every field through the scene validators (in the
    order ``Detector.detect`` checks a mapping: image, K, pose, boxes2d against the decoded
    size), NaN/inf-pose frames left out as ``skipped``. Frame ids are the image indices.

    (A Scene rather than mappings: ``detect`` then records no warnings, whose
    ``warnings.catch_warnings`` is process-global and unsafe with concurrent inferences.)
    """
    frames: list[Frame] = []
    skipped: list[SkippedFrame] = []
    decoded = map_frames(_decoded_or_error, req.images)  # on every core: cv2 frees the GIL
    for part, cam, pixels in zip(req.images, req.cameras, decoded):
        i, where = part.index, f"frame {part.index}"
        if isinstance(pixels, InvalidInput):  # raised here, in the order of the checks
            raise pixels
        try:
            image = validate_image(pixels, f"{where}.image")
        except SceneError as exc:
            raise invalid_input_from_scene_error(exc) from None
        K = _validated(validate_intrinsics, cam["K"], f"{where}.K", i, "K")
        pose = _validated(validate_pose, cam["pose"], f"{where}.pose", i, "pose")
        if pose is None:
            skipped.append(SkippedFrame(i, skip_reason(i)))
            continue
        size = (int(image.shape[1]), int(image.shape[0]))
        boxes = cam.get("boxes2d")
        b2 = None if boxes is None else _validated(validate_boxes2d, boxes, f"{where}.boxes2d",
                                                   i, "boxes2d", size)
        frames.append(Frame(frame_id=i, K=K, pose=pose, image_size=size, image=image,
                            boxes2d=b2))
    return Scene(scene_id="request", frames=tuple(frames), skipped=tuple(skipped))

