# A real cell: two Basler cameras (pylon) and the robot controller over Modbus TCP.
# The PLC reaches pivotd on the cell network at port 502 (the systemd unit grants
# CAP_NET_BIND_SERVICE). Install with `pip install pivotd[basler]`.

plc:
  host: 0.0.0.0
  port: 502
  allow: [192.168.10.10]        # the PLC only
  device_id: 1
  watchdog_s: 2.0               # no PLC heartbeat change for 2 s during a job -> Hold

robot:
  driver: modbus-tcp
  host: 192.168.10.20
  port: 502
  limits:                       # the robot's travel (the guard also reads the controller's)
    lower: {x: -50.0, y: -50.0, z: 0.0, azimuth: -360.0, tilt: -1.0}
    upper: {x: 500.0, y: 400.0, z: 400.0, azimuth: 360.0, tilt: 61.0}

cameras:
  x:
    driver: basler
    serial_number: "40012345"
  y:
    driver: basler
    serial_number: "40012346"

cell:
  reference_point_mm: [250.0, 180.0, 95.0]
  cameras:
    x: {ppmm: 359.774, image_y_sign: 1}
    y: {ppmm: 359.774, image_y_sign: -1}

tools:
  1:
    name: stylus 1 mm
    nominal_tcp_mm: [0.0, 0.0, -120.0]
    tip_radius_mm: 0.5
  2:
    name: cone 2 mm
    nominal_tcp_mm: [0.0, 0.0, -95.0]
    tip_radius_mm: 1.0

calibration:                    # the jobs (pivotd/procedure/config.py); every key optional
  poses: 8
  servo_tolerance_mm: 0.010
  quality: {max_u95_mm: 0.050}
  safety:                       # motion safety (docs/safety.md)
    max_tilt_deg: 50.0
    max_step_mm: 1.5
    job_timeout_s: 300.0
    # the tip stays in this box (base frame mm); measure the cell and list what the tool
    # must never touch (cameras, backlights, fixtures) under keep_out, e.g.
    #   - {name: camera x, min_mm: [x, y, z], max_mm: [x, y, z]}
    keep_in: {shape: box, min_mm: [205.0, 135.0, 75.0], max_mm: [295.0, 225.0, 245.0]}
    keep_out: []

vision:                         # the image pipeline (pivotd/vision/config.py); every key optional
  entry_side: right             # the tool enters the images from the right, tip pointing left

state_dir: /var/lib/pivotd
report_dir: /var/lib/pivotd/reports

# Report folders: pictures and retention (docs/install.md, "Disk"); the defaults fit a small
# cell PC. Pin a report to keep it: pivotd results --config THIS --pin SEQ
reports:
  images: all           # all | failed | none
  keep: {count: 1000, age_days: 365, total_mb: 2000}
  min_free_mb: 1000     # below it: old reports pruned first, then reports without pictures
logging:
  level: INFO
