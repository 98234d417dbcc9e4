"""MAVLink edge of the companion: the only package that imports pymavlink.

Public entry points (see each module for details):

* :mod:`companion.link.connection` -- ``parse_endpoint``, ``Link``, ``open_links``
* :mod:`companion.link.telemetry`  -- typed frozen samples and ``TelemetryDecoder``
* :mod:`companion.link.commands`   -- setpoint/command encoders and ``CommandSender``
* :mod:`companion.link.recorder`   -- ``TlogRecorder`` and ``EventLog``
* :mod:`companion.link.tlog`       -- fast streaming ``TlogReader``
"""
