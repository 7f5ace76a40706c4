# pivotd: the embedded default config - the whole simulated cell in process.
#
# `pivotd run` without --config uses this file: the robot and both cameras are the in-process
# simulated cell (scenes/default.yaml), and the PLC server listens on 127.0.0.1:5020.
# Real cells: see examples/. Validate a file with `pivotd check-config FILE`.
# Lengths mm, angles deg. Relative paths are relative to this file.

plc:
  host: 127.0.0.1       # bind address of the Modbus TCP server (0.0.0.0: every interface)
  port: 5020            # 502 needs CAP_NET_BIND_SERVICE (the systemd unit grants it)
  allow: []             # client addresses/networks accepted; empty: any (loopback only),
                        # `any` to accept every client on another interface knowingly
  device_id: 1          # Modbus unit id
  watchdog_s: null      # PLC heartbeat timeout (s) -> Hold; null: off
  # unit_ids: any                   # any Modbus unit id; device_id: only device_id (else 0x0B)
  # max_connections: 16             # PLC clients in all (plain + TLS)
  # max_connections_per_address: 4
  # idle_timeout_s: 60              # no request for this long: closed
  # frame_timeout_s: 5              # a frame must be complete this long after its first byte
  # tls: {cert: tls/server.pem, key: tls/server.key, ca: tls/ca.pem, port: 802}
  #                                 # Modbus/TCP Security, see docs/security.md

robot:
  driver: sim

cameras:
  x:
    driver: sim
  y:
    driver: sim

sim:
  scene: scenes/default.yaml

cell:
  reference_point_mm: [0.0, 0.0, 0.0]   # where the two views cross, robot base frame
  cameras:                              # nominal mapping: image x follows robot +z
    x: {ppmm: 359.774, image_y_sign: 1}  # image y follows robot x times the sign
    y: {ppmm: 359.774, image_y_sign: 1}  # image y follows robot y times the sign

tools:
  1:
    name: stylus 1 mm
    nominal_tcp_mm: [0.0, 0.0, -120.0]   # flange -> pivot
    tip_radius_mm: 0.5

logging:
  level: INFO

# state_dir: results history and the camera-to-robot transform. Default: $STATE_DIRECTORY
# (systemd StateDirectory=), else $XDG_STATE_HOME/pivotd, else ~/.local/state/pivotd.
# report_dir: one folder per calibration. Default: <state_dir>/reports.
