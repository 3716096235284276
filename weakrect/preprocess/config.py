"""The whole configuration of `weakrect preprocess`: one section per stage, plus how the work runs.

Every setting is a field of a section dataclass (``weakrect.config.setting``); this module only
composes them. Named presets live in ``presets/<name>.toml`` beside it (``--preset``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from ..config import check, load_preset, merge, preset_names, resolve, setting, to_dict, validate_sections
from ..dataset.shards import ShardConfig
from .filters import FilterConfig
from .matching import ENGINES, MatchingConfig
from .pose import PoseConfig
from .rectify import RectifyConfig
from .sampling import SamplingConfig

DEFAULT_PRESET = "nyu"
BACKENDS = ("loky", "dask", "sequential")


@dataclass(frozen=True)
class ExecutionConfig:
    """Where and how the work runs. None of it changes what is written, so it is not part of a
    dataset's fingerprint: a run may be resumed with other values."""

    SECTION: ClassVar[str] = "execution"

    jobs: int = setting(-1, "Parallel worker processes: -1 for one per core, 1 to run in this process.")
    backend: str = setting("loky", "Where units run.", choices=BACKENDS)
    scheduler: str | None = setting(None, "Dask scheduler address for --backend dask (tcp://host:8786).")
    matcher: str = setting(
        "auto",
        "Ratio-test engine, identical output: float32 BLAS, bf16 (MKL's AMX product from torch's library, "
        "torch not imported), or int8 (oneDNN through torch); auto takes bf16, else int8, for runs long "
        "enough to repay loading it.",
        choices=("auto", *ENGINES),
    )

    def validate(self) -> None:
        check(self, "jobs", self.jobs >= 1 or self.jobs == -1, "must be >= 1, or -1 for one per core")
        check(
            self,
            "scheduler",
            self.backend != "dask" or bool(self.scheduler),
            "is needed with --backend dask (e.g. tcp://host:8786)",
        )


@dataclass(frozen=True)
class PreprocessConfig:
    """Every setting of `weakrect preprocess`, by section."""

    sampling: SamplingConfig = setting(default_factory=SamplingConfig)
    matching: MatchingConfig = setting(default_factory=MatchingConfig)
    pose: PoseConfig = setting(default_factory=PoseConfig)
    rectify: RectifyConfig = setting(default_factory=RectifyConfig)
    filter: FilterConfig = setting(default_factory=FilterConfig)
    shards: ShardConfig = setting(default_factory=ShardConfig)
    execution: ExecutionConfig = setting(default_factory=ExecutionConfig)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> PreprocessConfig:
        """Strict merge of a nested dict ``{"sampling": {...}, ...}``; unknown keys are errors."""
        return merge(cls, values)

    def validate(self) -> None:
        validate_sections(self)

    def identity(self) -> dict[str, Any]:
        """The sections that decide what is written (all but ``execution``): a dataset's fingerprint."""
        values = to_dict(self)
        values.pop("execution")
        return values


def presets() -> list[str]:
    """The names of the shipped presets."""
    return preset_names(__package__)


def preset(name: str) -> dict[str, Any]:
    """The sections a preset sets."""
    return load_preset(__package__, name)


def resolve_config(preset_name: str | None = DEFAULT_PRESET, *layers: dict[str, Any] | None) -> PreprocessConfig:
    """The defaults, then the preset, then each of ``layers`` (a config file, ``--set``, flags)."""
    return resolve(PreprocessConfig, preset(preset_name) if preset_name else None, *layers)
