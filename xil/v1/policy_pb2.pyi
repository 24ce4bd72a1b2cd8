from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Tensor(_message.Message):
    __slots__ = ("dtype", "shape", "data", "encoding")
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    data: bytes
    encoding: str
    def __init__(self, dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ..., data: _Optional[bytes] = ..., encoding: _Optional[str] = ...) -> None: ...

class TensorSpec(_message.Message):
    __slots__ = ("name", "dtype", "shape")
    NAME_FIELD_NUMBER: _ClassVar[int]
    DTYPE_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    name: str
    dtype: str
    shape: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, name: _Optional[str] = ..., dtype: _Optional[str] = ..., shape: _Optional[_Iterable[int]] = ...) -> None: ...

class RequestOptions(_message.Message):
    __slots__ = ("denoising_steps", "seed", "model", "deadline_ms")
    DENOISING_STEPS_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    MODEL_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_MS_FIELD_NUMBER: _ClassVar[int]
    denoising_steps: int
    seed: int
    model: str
    deadline_ms: float
    def __init__(self, denoising_steps: _Optional[int] = ..., seed: _Optional[int] = ..., model: _Optional[str] = ..., deadline_ms: _Optional[float] = ...) -> None: ...

class RtcPrefix(_message.Message):
    __slots__ = ("actions", "executed", "delay", "horizon", "method")
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    EXECUTED_FIELD_NUMBER: _ClassVar[int]
    DELAY_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    actions: Tensor
    executed: int
    delay: int
    horizon: int
    method: str
    def __init__(self, actions: _Optional[_Union[Tensor, _Mapping]] = ..., executed: _Optional[int] = ..., delay: _Optional[int] = ..., horizon: _Optional[int] = ..., method: _Optional[str] = ...) -> None: ...

class GetPolicyInfoRequest(_message.Message):
    __slots__ = ("model",)
    MODEL_FIELD_NUMBER: _ClassVar[int]
    model: str
    def __init__(self, model: _Optional[str] = ...) -> None: ...

class PolicyInfo(_message.Message):
    __slots__ = ("model", "version", "observations", "action_dim", "chunk_length", "obs_history", "control_rate_hz", "min_denoising_steps", "max_denoising_steps", "default_denoising_steps", "components", "runtime", "action_low", "action_high", "metadata")
    class ComponentsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    class MetadataEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    MODEL_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    ACTION_DIM_FIELD_NUMBER: _ClassVar[int]
    CHUNK_LENGTH_FIELD_NUMBER: _ClassVar[int]
    OBS_HISTORY_FIELD_NUMBER: _ClassVar[int]
    CONTROL_RATE_HZ_FIELD_NUMBER: _ClassVar[int]
    MIN_DENOISING_STEPS_FIELD_NUMBER: _ClassVar[int]
    MAX_DENOISING_STEPS_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_DENOISING_STEPS_FIELD_NUMBER: _ClassVar[int]
    COMPONENTS_FIELD_NUMBER: _ClassVar[int]
    RUNTIME_FIELD_NUMBER: _ClassVar[int]
    ACTION_LOW_FIELD_NUMBER: _ClassVar[int]
    ACTION_HIGH_FIELD_NUMBER: _ClassVar[int]
    METADATA_FIELD_NUMBER: _ClassVar[int]
    model: str
    version: str
    observations: _containers.RepeatedCompositeFieldContainer[TensorSpec]
    action_dim: int
    chunk_length: int
    obs_history: int
    control_rate_hz: float
    min_denoising_steps: int
    max_denoising_steps: int
    default_denoising_steps: int
    components: _containers.ScalarMap[str, str]
    runtime: str
    action_low: float
    action_high: float
    metadata: _containers.ScalarMap[str, str]
    def __init__(self, model: _Optional[str] = ..., version: _Optional[str] = ..., observations: _Optional[_Iterable[_Union[TensorSpec, _Mapping]]] = ..., action_dim: _Optional[int] = ..., chunk_length: _Optional[int] = ..., obs_history: _Optional[int] = ..., control_rate_hz: _Optional[float] = ..., min_denoising_steps: _Optional[int] = ..., max_denoising_steps: _Optional[int] = ..., default_denoising_steps: _Optional[int] = ..., components: _Optional[_Mapping[str, str]] = ..., runtime: _Optional[str] = ..., action_low: _Optional[float] = ..., action_high: _Optional[float] = ..., metadata: _Optional[_Mapping[str, str]] = ...) -> None: ...

class ListPoliciesRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListPoliciesResponse(_message.Message):
    __slots__ = ("policies", "default_model")
    POLICIES_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_MODEL_FIELD_NUMBER: _ClassVar[int]
    policies: _containers.RepeatedCompositeFieldContainer[PolicyInfo]
    default_model: str
    def __init__(self, policies: _Optional[_Iterable[_Union[PolicyInfo, _Mapping]]] = ..., default_model: _Optional[str] = ...) -> None: ...

class PredictRequest(_message.Message):
    __slots__ = ("observations", "instruction", "options", "prefix")
    class ObservationsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...
    OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    PREFIX_FIELD_NUMBER: _ClassVar[int]
    observations: _containers.MessageMap[str, Tensor]
    instruction: str
    options: RequestOptions
    prefix: RtcPrefix
    def __init__(self, observations: _Optional[_Mapping[str, Tensor]] = ..., instruction: _Optional[str] = ..., options: _Optional[_Union[RequestOptions, _Mapping]] = ..., prefix: _Optional[_Union[RtcPrefix, _Mapping]] = ...) -> None: ...

class ActionChunk(_message.Message):
    __slots__ = ("actions", "denoising_steps", "inference_ms")
    ACTIONS_FIELD_NUMBER: _ClassVar[int]
    DENOISING_STEPS_FIELD_NUMBER: _ClassVar[int]
    INFERENCE_MS_FIELD_NUMBER: _ClassVar[int]
    actions: Tensor
    denoising_steps: int
    inference_ms: float
    def __init__(self, actions: _Optional[_Union[Tensor, _Mapping]] = ..., denoising_steps: _Optional[int] = ..., inference_ms: _Optional[float] = ...) -> None: ...

class PredictResponse(_message.Message):
    __slots__ = ("chunk",)
    CHUNK_FIELD_NUMBER: _ClassVar[int]
    chunk: ActionChunk
    def __init__(self, chunk: _Optional[_Union[ActionChunk, _Mapping]] = ...) -> None: ...

class StreamRequest(_message.Message):
    __slots__ = ("reset", "frame")
    RESET_FIELD_NUMBER: _ClassVar[int]
    FRAME_FIELD_NUMBER: _ClassVar[int]
    reset: Reset
    frame: Frame
    def __init__(self, reset: _Optional[_Union[Reset, _Mapping]] = ..., frame: _Optional[_Union[Frame, _Mapping]] = ...) -> None: ...

class Reset(_message.Message):
    __slots__ = ("instruction", "options", "start_frame_index")
    INSTRUCTION_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    START_FRAME_INDEX_FIELD_NUMBER: _ClassVar[int]
    instruction: str
    options: RequestOptions
    start_frame_index: int
    def __init__(self, instruction: _Optional[str] = ..., options: _Optional[_Union[RequestOptions, _Mapping]] = ..., start_frame_index: _Optional[int] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("observations", "predict", "options", "prefix")
    class ObservationsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: Tensor
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[Tensor, _Mapping]] = ...) -> None: ...
    OBSERVATIONS_FIELD_NUMBER: _ClassVar[int]
    PREDICT_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    PREFIX_FIELD_NUMBER: _ClassVar[int]
    observations: _containers.MessageMap[str, Tensor]
    predict: bool
    options: RequestOptions
    prefix: RtcPrefix
    def __init__(self, observations: _Optional[_Mapping[str, Tensor]] = ..., predict: _Optional[bool] = ..., options: _Optional[_Union[RequestOptions, _Mapping]] = ..., prefix: _Optional[_Union[RtcPrefix, _Mapping]] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: int
    message: str
    def __init__(self, code: _Optional[int] = ..., message: _Optional[str] = ...) -> None: ...

class StreamResponse(_message.Message):
    __slots__ = ("frame_index", "chunk", "ack", "error")
    FRAME_INDEX_FIELD_NUMBER: _ClassVar[int]
    CHUNK_FIELD_NUMBER: _ClassVar[int]
    ACK_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    frame_index: int
    chunk: ActionChunk
    ack: bool
    error: Error
    def __init__(self, frame_index: _Optional[int] = ..., chunk: _Optional[_Union[ActionChunk, _Mapping]] = ..., ack: _Optional[bool] = ..., error: _Optional[_Union[Error, _Mapping]] = ...) -> None: ...
