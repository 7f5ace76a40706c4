# pivotd: the embedded default config - the whole simulated cell in process.
#
# `pivotd run` without --config uses this file: the robot and both cameras are the in-process
# simulated cell (scenes/default.yaml), and the PLC server listens on 127.0.0.1:5020.
# Real cells: see examples/. Validate a file with `pivotd check-config FILE`.
# Lengths mm, angles deg. Relative paths are relative to this file.

plc:
  host: 127.0.0.1       # bind address of the Modbus TCP server (0.0.0.0: every interface)
  port: 5020            # 502 needs CAP_NET_BIND_SERVICE (the systemd unit grants it)
  allow: []             # client addresses accepted; empty: any
  device_id: 1          # Modbus unit id
  watchdog_s: null      # PLC heartbeat timeout (s) -> Hold; null: off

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
  name: ""                              # shown on the status page, in metrics and MQTT topics; "": host name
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

# The read-only status page, its JSON API and Prometheus /metrics (docs/status-page.md).
# http: null turns it off. allow/tls as for the PLC port.
http:
  host: 127.0.0.1       # loopback only; 0.0.0.0 to let the plant network see it
  port: 8020
  allow: []             # client addresses/networks accepted; empty: any that can reach it
  # tls: {cert: /etc/pivotd/page.crt, key: /etc/pivotd/page.key, client_ca: null}

# Publishing state, progress and results to an MQTT broker (docs/fleet.md); off unless set.
# Needs the mqtt extra: pip install 'pivotd[mqtt]'.
# mqtt:
#   host: broker.plant.local
#   port: 8883
#   tls: {ca: /etc/pivotd/plant-ca.crt, cert: /etc/pivotd/cell.crt, key: /etc/pivotd/cell.key}
#   username: null
#   password: null
#   topic_prefix: ""    # "": pivotd/<cell name>
#   buffer_max: 10000   # results kept on disk while the broker is away

# state_dir: results history and the camera-to-robot transform. Default: $STATE_DIRECTORY
# (systemd StateDirectory=), else $XDG_STATE_HOME/pivotd, else ~/.local/state/pivotd.
# report_dir: one folder per calibration. Default: <state_dir>/reports.
