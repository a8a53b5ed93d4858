"""CANopen master side: EDS, SDO, PDO images, CiA 402 state machine, EMCY."""

from drivers import native as _native

__path__ = _native.extend(__path__, __name__)  # the compiled build first, when fresh
