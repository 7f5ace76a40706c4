"""The OPC UA door of the daemon: OPC 30050 (PackML) plus pivotd's own objects (docs/opcua.md).

:mod:`pivotd.opcua.config` (the ``opcua`` config section) and :mod:`pivotd.opcua.model` (the
node table) import nothing heavy; :mod:`pivotd.opcua.server` needs asyncua."""
