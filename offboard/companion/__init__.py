"""The companion application: flight manager, vehicle session, telemetry intake, trace
writer, MAVSDK backend, and the ``fly``/``demo`` wiring (``app``). Never imports
``sitl_plant`` except the demo wiring, which starts the plant as a separate process."""
