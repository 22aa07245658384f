"""The MAVLink mission protocol on the companion: the protocol state machine the
companion and the bundled plant both serve (``protocol``), the companion's server around
it (``server``), the upload client (``upload``) and QGroundControl ``.plan`` /
``.waypoints`` import (``plan_import``)."""
