"""Windows into a running daemon: the status page and JSON API, Prometheus metrics, MQTT.

- :mod:`pivotd.web.hub`: the read-only view of the daemon (status snapshots, per-tool
  history, events) that everything below reads; fed by hooks of the service and the core.
- :mod:`pivotd.web.results`: a history record as shown (schema ``pivotd.result/1``);
  :mod:`pivotd.web.plchooks`: PLC request counters and client count;
  :mod:`pivotd.web.errortable`: code -> meaning from pivotd.errors;
  :mod:`pivotd.web.statediagram`: the PackML diagram as SVG from pivotd.daemon.packml.
- :mod:`pivotd.web.metrics`: ``/metrics`` with prometheus-client on its own registry.
- :mod:`pivotd.web.server`: the aiohttp app (page, server-sent events, JSON API, /metrics).
- :mod:`pivotd.web.mqtt`: the paho-mqtt publisher with its on-disk buffer (extra ``mqtt``).
- :mod:`pivotd.web.wiring`: builds and stops them for :class:`pivotd.daemon.service.Service`.

None of them sends a command to the core: commands stay with the PLC.
"""
