"""Typed errors raised by the library; only ``weakrect.cli`` turns them into messages and exit codes."""


class WeakrectError(Exception):
    """Base class of every error weakrect raises on purpose."""

    exit_code = 1


class InputError(WeakrectError):
    """Bad input or usage: missing intrinsics, unreadable files, wrong shapes. Exit code 2."""

    exit_code = 2


class ConfigError(InputError):
    """An invalid or unknown configuration value, or a config clash with existing output."""


class DatasetError(WeakrectError):
    """A weakrect dataset is missing, damaged or inconsistent with its manifest."""


class MatcherUnavailableError(ConfigError):
    """The ratio-test engine asked for (``--matcher bf16`` or ``int8``) cannot run in this process. Exit code 2."""


class OutputMismatchError(ConfigError):
    """OUTPUT holds a dataset made from another configuration or input, and no overwrite was asked for. Exit code 2."""


class NothingKeptError(WeakrectError):
    """A run finished but kept nothing: every candidate pair was rejected. Exit code 1."""


class OutputBusyError(InputError):
    """OUTPUT is locked by another weakrect run that is still working in it. Exit code 2."""


class Terminated(KeyboardInterrupt):
    """The process was asked to stop by SIGTERM (``kill``, ``timeout``, a cluster's time limit), handled
    as Ctrl-C is (training saves its checkpoint first); the CLI exits 143."""
