"""The MAVLink mission protocol on the companion: the server that accepts a ground
station's upload (``server``), the upload client (``upload``) and QGroundControl
``.plan`` / ``.waypoints`` import (``plan_import``)."""
