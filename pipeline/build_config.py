"""The settings of ``wam-cache build``: :class:`BuildConfig` (what to build, how, by which process) and the
Ray executor's :class:`RayConfig`. Plain typed data: importing this module reads nothing and starts nothing."""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from cache import schema
from cache.preprocess import PreprocessConfig
from cache.quant import QUANT_SCHEMES
from wamcore.device import parse_device_spec

from .splits import SampleConfig
from .teachers import NO_TEACHER


@dataclass(frozen=True)
class RayConfig:
    """Settings of the Ray executor (``wam-cache build --executor ray``)."""

    address: str | None = None
    """Cluster to join: None starts a local Ray instance (or uses one this process already started; $RAY_ADDRESS
    applies), ``auto`` joins the cluster started with ``ray start`` on this machine, ``HEAD_HOST:6379`` that one."""
    max_retries: int = 2
    """Times a failed shard is tried again before it is reported failed (2: three attempts in all)."""
    shards_per_task: int = 4
    """Shards per Ray task. More amortises the teacher load of a GPU task (a fresh process per task); fewer
    spreads small builds over more workers. Retries always run one shard per task."""
    num_cpus: float | None = None
    """CPUs each task asks for; None -> decode workers + 1 (the teacher and writer threads)."""
    num_gpus: float | None = None
    """GPUs each task asks for; None -> 1 with --device cuda (or auto on a cluster with GPUs), else 0. A
    fraction (0.5) shares a GPU."""

    def __post_init__(self) -> None:
        if self.max_retries < 0:
            raise ValueError(f"ray.max_retries must be >= 0, got {self.max_retries}")
        if self.shards_per_task < 1:
            raise ValueError(f"ray.shards_per_task must be >= 1, got {self.shards_per_task}")
        for name in ("num_cpus", "num_gpus"):
            v = getattr(self, name)
            if v is not None and v < 0:
                raise ValueError(f"ray.{name} must be >= 0, got {v}")


@dataclass(frozen=True)
class BuildConfig:
    """Everything ``wam-cache build`` needs. Fields marked *plan* are recorded in the cache and must be the
    same for every process filling one store; the others are per-process."""

    out: str
    """Output store: a directory or an fsspec URL such as s3://bucket/prefix/navtrain.zarr (plan: no)."""
    split: str | None = None
    """NAVSIM split name (navtrain, navtest, ...), resolved from a devkit checkout (plan)."""
    split_file: str | None = None
    """A scene-filter YAML instead of --split (plan)."""
    data_split: str | None = None
    """navsim_logs/ subfolder for --split-file (inferred from its log_names when None) (plan)."""
    data_root: str | None = None
    """OpenScene data root; None -> $OPENSCENE_DATA_ROOT."""
    devkit_root: str | None = None
    """NAVSIM devkit checkout for --split; None -> $NAVSIM_DEVKIT_ROOT."""
    teacher: str = "tiny"
    """Registered teacher, or ``none`` (``NO_TEACHER``): no teacher is loaded or run and the cache holds no
    features, for evaluation and prediction only (plan)."""
    teacher_weights: str | None = None
    """Local checkpoint of the teacher (its sha256 is recorded) (plan)."""
    teacher_options: dict[str, Any] = field(default_factory=dict)
    """Extra teacher constructor options, e.g. tiny's feature_dim / seed (plan)."""
    device: str = "cpu"
    """Teacher device: auto (cuda when torch can use a GPU here, else cpu), cpu, cuda or cuda:N (bf16 autocast on
    CUDA). Resolved once when the build starts; each shard records the resolved one (not in the plan: a build
    resumed on another device fills the same store)."""
    batch_size: int = 8
    """Frames per teacher call (plan: batch composition can change the last bits of the features)."""
    workers: int = 2
    """Image decode/preprocess worker processes; 0 decodes in the main process (no overlap; debugging)."""
    num_shards: int = 1
    """Number of cooperating build processes (e.g. a Slurm array's size); not the store's shard count."""
    shard_index: int = 0
    """This process's index in [0, num_shards): it fills the store's shards k with k % num_shards == shard_index."""
    strict: bool = False
    """Fail on the first bad input frame instead of recording it invalid."""
    frames_per_shard: int = schema.DEFAULT_FRAMES_PER_SHARD
    """Frames per Zarr shard (plan); 32 frames of 2048-d fp16 features = 201 MB objects: large enough
that object stores and file systems serve them at full rate, small enough for one writer to hold a shard."""
    feature_dtype: str = "float16"
    """Stored feature dtype: float16, float32 or int8 (8-bit codes + scales, cache.quant) (plan)."""
    feature_quant: str = schema.DEFAULT_FEATURE_QUANT
    """The 8-bit scheme of ``feature_dtype: int8`` (token or token_channel; plan); unused otherwise."""
    image_codec: str = "none"
    """How the crops are stored: none or zstd (plan; cache.schema.IMAGE_CODECS says when zstd pays)."""
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    sample: SampleConfig = field(default_factory=SampleConfig)
    prefetch_frames: int | None = None
    """Bound on frames being decoded or waiting for the teacher (~0.9 MB each); None -> max(4 * batch_size,
    4 * workers)."""
    mp_context: str = "forkserver"
    """Start method of the decode pool: forkserver or spawn (never fork: a forked child inherits
zarr's event-loop thread and torch's thread pools in an undefined state and can deadlock)."""
    progress: bool = True
    finalize: bool = True
    """Finalize at the end when every shard of the store is done."""
    storage_options: dict[str, Any] = field(default_factory=dict)
    """fsspec options for a URL ``out`` (endpoint_url, key, secret, ...); never recorded in the cache."""
    executor: str = "local"
    """Who processes the shards: ``local`` (this process and its decode pool) or ``ray`` (Ray tasks)."""
    ray: RayConfig = field(default_factory=RayConfig)
    """Ray executor settings (address, retries, shards per task, CPUs/GPUs per task)."""

    def __post_init__(self) -> None:
        if (self.split is None) == (self.split_file is None):
            raise ValueError("give exactly one of --split NAME and --split-file PATH")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.workers < 0:
            raise ValueError(f"workers must be >= 0, got {self.workers}")
        if self.num_shards < 1 or not 0 <= self.shard_index < self.num_shards:
            raise ValueError(f"--shard-index must be in [0, --num-shards={self.num_shards}), got {self.shard_index}")
        if self.frames_per_shard < 1:
            raise ValueError(f"frames_per_shard must be >= 1, got {self.frames_per_shard}")
        if self.feature_dtype not in schema.FEATURE_DTYPES:
            raise ValueError(f"feature_dtype must be one of {schema.FEATURE_DTYPES}, got {self.feature_dtype!r}")
        if self.feature_quant not in QUANT_SCHEMES:
            raise ValueError(f"feature_quant must be one of {QUANT_SCHEMES}, got {self.feature_quant!r}")
        if self.image_codec not in schema.IMAGE_CODECS:
            raise ValueError(f"image_codec must be one of {schema.IMAGE_CODECS}, got {self.image_codec!r}")
        parse_device_spec(self.device)
        if self.mp_context not in ("forkserver", "spawn"):
            raise ValueError(f"mp_context must be forkserver or spawn, got {self.mp_context!r}")
        if self.executor not in ("local", "ray"):
            raise ValueError(f"executor must be local or ray, got {self.executor!r}")
        if not self.has_teacher and (self.teacher_weights is not None or self.teacher_options):
            given = "--teacher-weights" if self.teacher_weights is not None else "--teacher-option"
            raise ValueError(f"--teacher {NO_TEACHER} loads no teacher, so {given} has nothing to apply to; "
                             f"drop it or name a teacher")

    @property
    def has_teacher(self) -> bool:
        """False for ``--teacher none``: no teacher, no features in the cache."""
        return self.teacher != NO_TEACHER

    def plan_config(self) -> dict[str, Any]:
        """The fields that determine the stored bytes (recorded as the ``build_config`` attribute): a resume, a
        Slurm array task or a Ray driver is refused when one of them differs, and only then. Options that
        change no byte are not recorded: workers, device, the decode queue, the executor, the progress bar,
        and a teacher-less build's batch size (with a teacher it stays: the batch is the teacher's GEMM shape,
        whose blocking can change the features' float rounding)."""
        split_file = None
        if self.split_file:  # by name and content, not path: every machine of a Slurm array must agree
            p = Path(self.split_file)
            split_file = {"name": p.name, "sha256": hashlib.sha256(p.read_bytes()).hexdigest()}
        return {
            "split": self.split,
            "split_file": split_file,
            "data_split": self.data_split,
            "teacher": self.teacher,
            "teacher_options": dict(sorted(self.teacher_options.items())),
            **({"batch_size": self.batch_size} if self.has_teacher else {}),
            "frames_per_shard": self.frames_per_shard,
            "feature_dtype": self.feature_dtype,
            # Only an int8 build records its scheme: a float build's record (and fingerprint) stays as before.
            **({"feature_quant": self.feature_quant} if self.feature_dtype == "int8" else {}),
            "image_codec": self.image_codec,
            "sample": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self.sample).items()},
        }
