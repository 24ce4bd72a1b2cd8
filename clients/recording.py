"""Episode recordings (``xil eval --record DIR``): one msgpack stream per episode.

A recording is a file of concatenated msgpack messages (arrays in openpi's tagged-map layout,
``xil.msgpack_arrays``; never pickle): one header, one message per frame sent to the server,
then a footer. A camera frame sent as JPEG or PNG (``xil eval --jpeg-quality``) is recorded as
the very file sent (an ``__image__`` map) and read back decoded, as the server decoded it. Each message is written and flushed as soon as it is complete, so a crash loses
at most the frame being written. The fields are specified in docs/recordings.md; ``read``
checks every one of them and names the frame of anything wrong.

A frame is written when the next frame is sent (or the episode ends), because it holds the
actions executed after it. The recorder attaches to the episode loop
(``clients.sim.runner.run_episode``) by wrapping its session, which records what is sent and
returned, and its simulator, which records what is executed; the loop itself is unchanged.
"""

from __future__ import annotations

import datetime
import math
import reprlib
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from google.protobuf.json_format import MessageToDict

from xil import images, msgpack_arrays, tensors

FORMAT = "xil-episode-recording"
VERSION = 1
SUFFIX = ".xilrec"


class RecordingError(ValueError):
    """A file that is not a readable recording; the message names the frame."""


def task_name(options: Any, episode: Any) -> str:
    """``Lift`` for robosuite, ``<suite>-task<i>`` for LIBERO (``libero_object-task3``).
    ``options``: an EvalConfig or a SuiteConfig."""
    if episode.init_state is not None:
        return f"{options.suite}-task{episode.task}"
    return str(options.task)


def episode_name(options: Any, episode: Any) -> str:
    """The file name of ``episode``'s recording: ``<task>-seed<seed>.xilrec`` for robosuite
    (``Lift-seed100000.xilrec``), ``<suite>-task<i>-init<j>.xilrec`` for LIBERO
    (``libero_object-task3-init7.xilrec``)."""
    if episode.init_state is not None:
        return f"{task_name(options, episode)}-init{episode.init_state}{SUFFIX}"
    return f"{task_name(options, episode)}-seed{episode.seed}{SUFFIX}"


def check_directory(options: Any, episodes: Any) -> None:
    """Create ``options.record`` and refuse to overwrite a recording already in it, before
    any episode runs (a worker finding one would fail mid-evaluation)."""
    if not options.record:
        return
    if options.realtime is not None:
        # A replay resends frames on one synchronous session; a real-time episode's requests
        # (strategies, prefixes, in-flight chunks) are not what such a replay could repeat.
        raise ValueError(
            "--record records synchronous episodes; it cannot be combined with --realtime "
            "(run the real-time evaluation without --record)"
        )
    folder = Path(options.record)
    folder.mkdir(parents=True, exist_ok=True)
    taken = [n for n in (episode_name(options, e) for e in episodes) if (folder / n).exists()]
    if taken:
        raise ValueError(
            f"--record {folder}: {len(taken)} recordings exist already (e.g. {taken[0]}); "
            "choose an empty directory"
        )


def header(options: Any, info: Any, episode: Any) -> dict[str, Any]:
    """The header message: what replaying the episode needs (``session``: the Reset the
    session sent) and what identifies it. ``info``: the PolicyInfo the server returned."""
    return {
        "kind": "header",
        "format": FORMAT,
        "version": VERSION,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "model": model_info(info),
        "task": task_name(options, episode),
        "session": {
            "model": options.model,
            "instruction": episode.instruction,
            "denoising_steps": options.denoising_steps,
            "seed": episode.seed,
        },
        "episode": {**episode.label(), "horizon": episode.horizon},
        "options": options.to_report(),
    }


def model_info(info: Any) -> dict[str, Any]:
    """A PolicyInfo as a plain dict: every field (zeros and empty shapes too), shapes as
    integers (protobuf's JSON mapping spells int64 as strings)."""
    out = MessageToDict(
        info, preserving_proto_field_name=True, always_print_fields_with_no_presence=True
    )
    for spec in out["observations"]:
        spec["shape"] = [int(d) for d in spec["shape"]]
    return out


class Recorder:
    """Writes one episode's recording, message by message."""

    def __init__(self, file: IO[bytes], action_dim: int) -> None:
        self.file = file
        self.action_dim = action_dim
        self.frames = 0
        self._pending: dict[str, Any] | None = None  # the last frame, until its actions end
        self._executed: list[np.ndarray] = []

    def write(self, message: dict[str, Any]) -> None:
        self.file.write(msgpack_arrays.packb(message))
        self.file.flush()  # in the OS's hands: a crash of this process loses nothing written

    def frame(
        self,
        sent: dict[str, np.ndarray | images.EncodedImage],
        predict: bool,
        chunk: Any,
        round_trip_ms: float,
    ) -> None:
        """A frame was sent (``sent``: the arrays, or encoded files, as sent after ``prepare``)
        and answered (``chunk``: a clients.client.Chunk, or None for ``predict=False``)."""
        self._flush_frame()
        self._pending = {
            "kind": "frame",
            "index": self.frames,
            "predict": predict,
            "observations": sent,
            "chunk": None if chunk is None else np.asarray(chunk.actions),
            "denoising_steps": None if chunk is None else chunk.denoising_steps,
            "inference_ms": None if chunk is None else chunk.inference_ms,
            "round_trip_ms": round_trip_ms,
        }
        self.frames += 1

    def executed(self, action: np.ndarray) -> None:
        self._executed.append(np.asarray(action))

    def _flush_frame(self) -> None:
        if self._pending is None:
            return
        executed = np.stack(self._executed) if self._executed else np.zeros((0, self.action_dim))
        self.write({**self._pending, "executed": executed})
        self._pending, self._executed = None, []

    def finish(self, success: bool, length: int) -> None:
        self._flush_frame()
        self.write({"kind": "footer", "success": success, "length": length, "frames": self.frames})

    def attach(self, session: Any, sim: Any) -> tuple[Any, Any]:
        """The episode loop's session and simulator, recording what passes through them."""
        return _RecordingSession(self, session), _RecordingSim(self, sim)


class _NoRecorder:
    """Without ``--record``: the loop's session and simulator, untouched."""

    def attach(self, session: Any, sim: Any) -> tuple[Any, Any]:
        return session, sim

    def finish(self, success: bool, length: int) -> None:
        pass


class _RecordingSession:
    def __init__(self, recorder: Recorder, session: Any) -> None:
        self.recorder, self.session = recorder, session

    def step(self, frame: Mapping[str, np.ndarray], predict: bool = True) -> Any:
        # What Session.step sends: the declared keys in their dtypes (read back from the very
        # tensors prepare builds, so the recording cannot drift from the wire). A camera frame
        # sent encoded stays the encoded file: recorded and sent as the same bytes.
        prepared = self.session.client.prepare(frame)
        sent = {k: tensors.received(t, k) for k, t in prepared.items()}
        start = time.perf_counter()
        chunk = self.session.step(sent, predict=predict)
        self.recorder.frame(sent, predict, chunk, (time.perf_counter() - start) * 1e3)
        return chunk


class _RecordingSim:
    def __init__(self, recorder: Recorder, sim: Any) -> None:
        self.recorder, self.sim = recorder, sim

    def step(self, env: Any, action: np.ndarray) -> dict[str, np.ndarray]:
        self.recorder.executed(action)
        return dict(self.sim.step(env, action))

    def __getattr__(self, name: str) -> Any:  # the rest of the Simulator, unrecorded
        return getattr(self.sim, name)


@contextmanager
def open_episode(options: Any, info: Any, episode: Any) -> Iterator[Recorder | _NoRecorder]:
    """The recorder of one episode: writes ``options.record``/``episode_name`` when the
    evaluation records (``options.record`` set), else records nothing. An episode that raises
    leaves its recording without a footer (``read`` reports it as incomplete)."""
    if not options.record:
        yield _NoRecorder()
        return
    path = Path(options.record) / episode_name(options, episode)
    with path.open("xb") as file:  # "x": never overwrite (check_directory said why first)
        recorder = Recorder(file, int(info.action_dim))
        recorder.write(header(options, info, episode))
        yield recorder


# --- reading ------------------------------------------------------------------------------

# What one message of a recording may declare (msgpack_arrays.Limits): a header with the
# model's info, the evaluation's options and free-form metadata, or a frame of the model's
# observations; far beyond what the writer writes, far below what would cost a reader.
LIMITS = msgpack_arrays.Limits(
    max_array_len=1 << 12, max_map_len=1 << 10, max_str_len=16 << 20, max_containers=1 << 13
)
MAX_DEPTH = 16  # nesting levels of a header value (json.dumps recurses once per level)

# The header's fields (docs/recordings.md) and their types. Every other value in it (the
# evaluation's options, the episode's label, the model's free-form maps) must be a plain
# msgpack value: what ``xil replay --info`` prints as JSON.
HEADER_FIELDS = {
    "format": str,
    "version": int,
    "created": str,
    "model": dict,
    "task": str,
    "session": dict,
    "episode": dict,
    "options": dict,
}
SESSION_FIELDS = {"model": str, "instruction": str, "seed": int}
EPISODE_FIELDS = {"seed": int, "horizon": int}
# The model's PolicyInfo (model_info): what a reader needs, and the types of the rest.
MODEL_FIELDS = {"action_dim": int, "chunk_length": int}
MODEL_OPTIONAL = {
    "model": str,
    "version": str,
    "obs_history": int,
    "control_rate_hz": float,
    "min_denoising_steps": int,
    "max_denoising_steps": int,
    "default_denoising_steps": int,
    "components": dict,
    "runtime": str,
    "action_low": float,
    "action_high": float,
    "metadata": dict,
}


@dataclass(frozen=True)
class Frame:
    index: int
    predict: bool
    observations: dict[str, np.ndarray]  # key -> *frame (as sent)
    chunk: np.ndarray | None  # (chunk_length, action_dim) float32; None when predict is False
    executed: np.ndarray  # (n <= chunk_length, action_dim) float64: executed after this frame
    round_trip_ms: float
    inference_ms: float | None


@dataclass(frozen=True)
class Recording:
    header: dict[str, Any]
    frames: list[Frame]
    footer: dict[str, Any] | None  # None: the episode did not finish (the writer crashed)


@dataclass(frozen=True)
class _Layout:
    """What the header says every frame holds."""

    specs: dict[str, tuple[str, tuple[int, ...]]]  # observation -> (dtype name, frame shape)
    action_dim: int
    chunk_length: int
    horizon: int


def read(path: Path) -> Recording:
    """Read and check a whole recording; anything wrong raises RecordingError naming the
    file and the frame."""
    messages = _messages(path)
    try:
        head, layout = _header(next(messages, None))
        frames: list[Frame] = []
        footer = None
        executed = 0  # actions, all frames so far
        for message in messages:
            if footer is not None:
                raise RecordingError(
                    f"a message follows the footer (after frame {len(frames) - 1})"
                )
            if _kind(message) == "footer":
                footer = _footer(message, len(frames), executed)
                continue
            frame = _frame(message, len(frames), layout)
            executed += len(frame.executed)
            if executed > layout.horizon:
                raise RecordingError(
                    f"frame {frame.index}: {executed} actions executed, beyond the episode's "
                    f"horizon of {layout.horizon}"
                )
            frames.append(frame)
    except RecordingError as err:
        raise RecordingError(f"{path}: {err}") from None
    return Recording(head, frames, footer)


def _messages(path: Path) -> Iterator[Any]:
    """The file's messages; a message that does not decode or is cut short raises
    RecordingError naming its place (message 0 is the header, message i the frame i - 1)."""
    with Path(path).open("rb") as stream:
        count = 0
        try:
            for message in msgpack_arrays.unpack_stream(stream, limits=LIMITS):
                yield message
                count += 1
        except tensors.TensorError as err:
            raise RecordingError(_bad_message(count, err)) from None
        if count == 0:
            raise RecordingError("the file is empty, a recording header expected")


def _bad_message(count: int, err: Exception) -> str:
    """Where a bad message sits, given the ``count`` whole messages before it: a message cut
    short cannot say what it was, so after the last whole frame it is that frame's successor
    or the footer."""
    if count == 0:
        return f"the header is unreadable ({err})"
    whole = {1: "no frame is whole", 2: "frame 0 is whole"}.get(
        count, f"frames 0-{count - 2} are whole"
    )
    return f"frame {count - 1} (or the footer) is unreadable or cut short ({err}); {whole}"


def _header(message: Any) -> tuple[dict[str, Any], _Layout]:
    """The header, checked, and what it says the frames hold."""
    if _kind(message) != "header":
        raise RecordingError("the first message is not a recording header")
    if not (isinstance(message.get("format"), str) and message["format"] == FORMAT):
        raise RecordingError(f"format {_short(message.get('format'))}, {FORMAT!r} expected")
    if not (_is(message.get("version"), int) and message["version"] == VERSION):
        raise RecordingError(
            f"format version {_short(message.get('version'))}; this reader reads version {VERSION}"
        )
    _fields(message, HEADER_FIELDS, "header")
    _fields(message["session"], SESSION_FIELDS, "header session")
    _optional(message["session"], {"denoising_steps": int}, "header session", nil=True)
    _fields(message["episode"], EPISODE_FIELDS, "header episode")
    _optional(message["episode"], {"task": str, "init_state": int}, "header episode")
    model = message["model"]
    specs = _specs(model)
    _fields(model, MODEL_FIELDS, "header model")
    _optional(model, MODEL_OPTIONAL, "header model")
    for name in ("action_dim", "chunk_length"):
        if model[name] < 1:
            raise RecordingError(f"header model: {name} is {model[name]}, at least 1 expected")
    rate = model.get("control_rate_hz", 0.0)
    if not (math.isfinite(rate) and rate >= 0):
        raise RecordingError(
            f"header model: control_rate_hz is {rate}, a finite number >= 0 expected"
        )
    for name in ("components", "metadata"):
        for key, value in model.get(name, {}).items():
            if not (isinstance(key, str) and isinstance(value, str)):
                raise RecordingError(
                    f"header model {name}: {_short(key)} -> {_describe(value)}, a map of "
                    "strings to strings expected"
                )
    layout = _Layout(
        specs, model["action_dim"], model["chunk_length"], message["episode"]["horizon"]
    )
    _plain(message, "header", 0)  # the rest: nothing --info could not print
    return message, layout


def _specs(model: dict[str, Any]) -> dict[str, tuple[str, tuple[int, ...]]]:
    """The header model's observations: name -> (dtype name, frame shape)."""
    specs = model.get("observations")
    if not isinstance(specs, list) or not all(isinstance(o, dict) for o in specs):
        raise RecordingError("header: model observations is not a list of {name, dtype, shape}")
    out: dict[str, tuple[str, tuple[int, ...]]] = {}
    for spec in specs:
        _fields(spec, {"name": str, "dtype": str, "shape": list}, "header model observation")
        where = f"header model observation {_short(spec['name'])}"
        if spec["name"] in out:
            raise RecordingError(f"{where}: declared twice")
        if spec["dtype"] not in tensors.DTYPES:
            raise RecordingError(
                f"{where}: dtype {_short(spec['dtype'])}, one of {', '.join(tensors.DTYPES)} "
                "expected"
            )
        shape = spec["shape"]
        if len(shape) > tensors.MAX_RANK or not all(_is(d, int) and d >= 0 for d in shape):
            raise RecordingError(
                f"{where}: shape {_short(shape)}, a list of at most {tensors.MAX_RANK} "
                "integers >= 0 expected"
            )
        out[spec["name"]] = (spec["dtype"], tuple(shape))
    return out


def _observations(
    observations: Any, specs: dict[str, tuple[str, tuple[int, ...]]], where: str
) -> dict[str, np.ndarray]:
    """The frame's observations, which must be the header model's keys, dtypes and shapes."""
    if not isinstance(observations, dict):
        raise RecordingError(
            f"{where}: observations is {type(observations).__name__}, a map expected"
        )
    if set(observations) != set(specs):
        raise RecordingError(
            f"{where}: observations {_short(sorted(map(str, observations)))}, the model declares "
            f"{sorted(specs)}"
        )
    for key, (dtype, shape) in specs.items():
        value = observations[key]
        if isinstance(value, images.EncodedImage):  # a frame sent as JPEG / PNG: its pixels
            try:
                value = observations[key] = value.decode(f"observation {key!r}")
            except tensors.TensorError as err:
                raise RecordingError(f"{where}: {err}") from None
        if not isinstance(value, np.ndarray) or (value.dtype.name, value.shape) != (dtype, shape):
            raise RecordingError(
                f"{where}: observation {key!r} is {_describe(value)}, the model declares "
                f"{dtype} {shape}"
            )
    return observations


def _describe(value: Any) -> str:
    """What arrived, short: an array's dtype and shape, else the type (never the value,
    which may be megabytes)."""
    if isinstance(value, np.ndarray):
        return f"{value.dtype.name} {value.shape}"
    if isinstance(value, np.generic):
        return f"a numpy {value.dtype.name}"
    return "nil" if value is None else type(value).__name__


def _kind_of(value: Any) -> str:
    """What arrived where a plain value was expected."""
    return f"an array {_describe(value)}" if isinstance(value, np.ndarray) else _describe(value)


_REPR = reprlib.Repr()  # a value quoted in an error: a few levels, items and characters
_REPR.maxlevel, _REPR.maxlist, _REPR.maxdict = 3, 8, 8
_REPR.maxstring = _REPR.maxother = 60


def _short(value: Any) -> str:
    return _REPR.repr(value)


def _fields(message: dict[str, Any], fields: Mapping[str, type], where: str) -> None:
    """``message`` has each of ``fields``, of its type."""
    for name in fields:
        if name not in message:
            raise RecordingError(f"{where}: field {name!r} is missing")
    _optional(message, fields, where)


def _optional(
    message: dict[str, Any], fields: Mapping[str, type], where: str, nil: bool = False
) -> None:
    """Each of ``fields`` that ``message`` has is of its type (or nil, where ``nil``)."""
    for name, kind in fields.items():
        if name not in message or (nil and message[name] is None):
            continue
        if not _is(message[name], kind):
            raise RecordingError(
                f"{where}: field {name!r} is {_kind_of(message[name])}, {kind.__name__} expected"
            )


def _is(value: Any, kind: type) -> bool:
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    return isinstance(value, kind)


def _kind(message: Any) -> Any:
    """A message's ``kind`` (None when it is not a map with a string kind)."""
    kind = message.get("kind") if isinstance(message, dict) else None
    return kind if isinstance(kind, str) else None


def _plain(value: Any, where: str, depth: int) -> None:
    """``value`` holds only nil, booleans, numbers, strings, lists and maps with string keys
    (what JSON can print), nested at most MAX_DEPTH levels."""
    if value is None or isinstance(value, bool | int | float | str):
        return
    if depth >= MAX_DEPTH:
        raise RecordingError(f"{where} is nested deeper than {MAX_DEPTH} levels")
    if isinstance(value, list):
        for i, item in enumerate(value):
            _plain(item, f"{where}[{i}]", depth + 1)
    elif isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise RecordingError(
                    f"{where}: key {_short(key)} is {_describe(key)}, str expected"
                )
            _plain(item, f"{where} {key!r}" if depth else f"{where} {key}", depth + 1)
    else:
        raise RecordingError(
            f"{where} is {_kind_of(value)}, a plain msgpack value expected (nil, a bool, "
            "number or string, or a list or map of them)"
        )


def _frame(message: Any, index: int, layout: _Layout) -> Frame:
    where = f"frame {index}"
    if _kind(message) != "frame":
        raise RecordingError(f"{where}: not a frame message")
    if not (_is(message.get("index"), int) and message["index"] == index):
        raise RecordingError(f"{where}: it says it is frame {_short(message.get('index'))}")
    _fields(message, {"predict": bool, "round_trip_ms": float}, where)
    _optional(message, {"denoising_steps": int, "inference_ms": float}, where, nil=True)
    observations = _observations(message.get("observations"), layout.specs, where)
    chunk = message.get("chunk")
    if message["predict"] != (chunk is not None):
        raise RecordingError(
            f"{where}: predict is {message['predict']} but the frame "
            f"{'has no' if message['predict'] else 'has a'} chunk"
        )
    dim, length = layout.action_dim, layout.chunk_length
    if chunk is not None and not _matrix(chunk, length, length, dim, "float32"):
        raise RecordingError(
            f"{where}: chunk is {_describe(chunk)}, ({length}, {dim}) float32 expected"
        )
    # At most a chunk's actions run before the next frame is sent (docs/recordings.md).
    executed = message.get("executed")
    if not _matrix(executed, 0, length, dim, "float64"):
        raise RecordingError(
            f"{where}: executed is {_describe(executed)}, (n <= {length}, {dim}) float64 expected"
        )
    inference = message.get("inference_ms")
    return Frame(
        index=index,
        predict=message["predict"],
        observations=observations,
        chunk=chunk,
        executed=executed,
        round_trip_ms=float(message["round_trip_ms"]),
        inference_ms=None if inference is None else float(inference),
    )


def _matrix(value: Any, low: int, high: int, columns: int, dtype: str) -> bool:
    """Whether ``value`` is a (low..high, columns) array of ``dtype``."""
    return (
        isinstance(value, np.ndarray)
        and value.dtype.name == dtype
        and value.ndim == 2
        and low <= value.shape[0] <= high
        and value.shape[1] == columns
    )


def _footer(message: dict[str, Any], frames: int, executed: int) -> dict[str, Any]:
    _fields(message, {"success": bool, "length": int, "frames": int}, "footer")
    if message["frames"] != frames:
        raise RecordingError(f"the footer counts {message['frames']} frames, the file has {frames}")
    if message["length"] != executed:
        raise RecordingError(
            f"the footer says {message['length']} steps were executed, the frames hold {executed}"
        )
    return message
