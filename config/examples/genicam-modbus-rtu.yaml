# A real cell: two GenICam (USB3 Vision / GigE Vision) cameras through a GenTL producer and the
# robot controller as a Modbus RTU slave on RS-485. The PLC talks Modbus TCP to pivotd and,
# optionally, as RTU master on a second serial line. Install with `pip install pivotd[genicam]`.

plc:
  host: 0.0.0.0
  port: 5020
  allow: [192.168.10.10]        # the PLC only (plain TCP on a cell network needs a list)
  device_id: 1
  watchdog_s: 2.0               # no PLC heartbeat change for 2 s during a job -> Hold
  rtu:                          # pivotd as an RTU slave for the PLC, same registers
    port: /dev/ttyUSB1
    baudrate: 19200
    parity: N

robot:
  driver: modbus-rtu
  port: /dev/ttyUSB0
  baudrate: 115200
  parity: N
  device_id: 1

cameras:
  x:
    driver: genicam
    cti: /opt/mvIMPACT_Acquire/lib/x86_64/mvGenTLProducer.cti
    serial_number: "GX000123"
  y:
    driver: genicam
    cti: /opt/mvIMPACT_Acquire/lib/x86_64/mvGenTLProducer.cti
    serial_number: "GX000124"

cell:
  reference_point_mm: [0.0, 0.0, 0.0]
  cameras:
    x: {ppmm: 250.0, image_y_sign: 1}
    y: {ppmm: 250.0, image_y_sign: 1}

tools:
  1:
    name: stylus 1 mm
    nominal_tcp_mm: [0.0, 0.0, -120.0]
    tip_radius_mm: 0.5

# state_dir omitted: $STATE_DIRECTORY under systemd (StateDirectory=pivotd)
# Report folders: pictures and retention (docs/install.md, "Disk"); the defaults fit a small
# cell PC. Pin a report to keep it: pivotd results --config THIS --pin SEQ
reports:
  images: all           # all | failed | none
  keep: {count: 1000, age_days: 365, total_mb: 2000}
  min_free_mb: 1000     # below it: old reports pruned first, then reports without pictures
logging:
  level: INFO
