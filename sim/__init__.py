"""The built-in quadrotor MAVLink simulator (a vehicle: it speaks only MAVLink and does not
import mbc_gcs). Built in issue 3; empty for now."""

__all__: tuple[str, ...] = ()
