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
