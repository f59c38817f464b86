"""tosm_monitor: online tip-over stability margin for wheeled mobile manipulators."""

__version__ = '0.1.0'
