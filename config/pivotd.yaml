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
    # tip_roundness_mm: 0.005            # largest minus smallest tip radius (mm): carried into
                                        # the TCP's bound; not given: the bound assumes a round tip
    # tool-health limits (docs/tool-health.md), all optional: uncomment to get a verdict
    # tip_radius_tolerance_mm: 0.003     # radius within 0.5 +- 0.003 mm
    # max_roundness_mm: 0.005            # out-of-roundness (a flat's depth, the radius spread)
    # max_stem_angle_deg: 0.1            # body axis to flange axis (bent, crooked)
    # max_ball_offset_mm: 0.005          # ball centre off the body axis (eccentric)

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

# The OPC UA server (OPC 30050 PackML, docs/opcua.md): without this section it runs on
# 127.0.0.1:4840 with SecurityPolicy None, anonymous read-only and no users (a port that is
# taken is logged, not fatal); opcua: null turns it off. Off loopback: secure policies only.
# opcua:
#   host: 0.0.0.0
#   port: 4840
#   security: [Basic256Sha256, Aes256_Sha256_RsaPss]   # SignAndEncrypt; `pivotd opcua make-certs`
#   certificate: /etc/pivotd/opcua/server.der
#   private_key: /etc/pivotd/opcua/server-key.pem
#   trust_dir: /etc/pivotd/opcua/trusted
#   anonymous: read                       # or off
#   users:
#     plc: {role: operator, certificate: /etc/pivotd/opcua/users/operator.der}
#     scada: {role: monitor, password_hash: "scrypt$..."}   # pivotd opcua hash-password

# Report folders (docs/install.md, "Disk"): which pictures are kept and how many reports.
# The oldest go first, never the newest good and newest failed of a tool nor a pinned one
# (`pivotd results --pin SEQ`). Below min_free_mb free on the report/state volume old reports
# are deleted before a report is written; if that is not enough, reports are written without
# pictures and "disk low" shows (status page, /metrics, PLC STATUS_BITS b11); jobs run on.
reports:
  images: all           # all | failed (only failed jobs' pictures) | none
  keep:
    count: 1000         # report folders (null: no limit)
    age_days: 365       # days since the job (null: no limit)
    total_mb: 2000      # all report folders together, MB (null: no limit)
  min_free_mb: 1000     # free-space floor, MB

# state_dir: results history and the camera-to-robot transform. Default: $STATE_DIRECTORY
# (systemd StateDirectory=), else $XDG_STATE_HOME/pivotd, else ~/.local/state/pivotd.
# report_dir: one folder per calibration. Default: <state_dir>/reports.
# worker_processes: true (default): each camera's image is located, and each job's report
# drawn, in worker processes, so the event loop answering the PLC never waits for them
# (docs/install.md); false: in threads of the daemon.

# Motion safety (docs/safety.md): every move's whole path is checked before it is sent.
# The zones are the simulated cell's (scenes/default.yaml `obstacles`, grown by 2 mm);
# a real cell MUST describe its own cameras, backlights and fixtures here.
calibration:
  safety:
    keep_in: {shape: box, min_mm: [-44.0, -44.0, -19.0], max_mm: [44.0, 44.0, 149.0]}  # tip
    keep_out:                           # flange and tool never touch these (base frame)
      - {name: camera x, min_mm: [-37.0, -252.0, -37.0], max_mm: [37.0, -68.0, 37.0]}
      - {name: backlight x, min_mm: [-42.0, 58.0, -37.0], max_mm: [42.0, 77.0, 37.0]}
      - {name: camera y, min_mm: [-252.0, -37.0, -37.0], max_mm: [-68.0, 37.0, 37.0]}
      - {name: backlight y, min_mm: [58.0, -42.0, -37.0], max_mm: [77.0, 42.0, 37.0]}
    clearance_mm: 4.0                   # kept from every keep-out box (docs/safety.md)
    floor_z_mm: -30.0                   # the cell floor: no tool of the table below it
    tool_check: {max_tip_error_mm: 2.5, radius_tolerance: 0.2}  # confirming the mounted tool
    max_speed_mm_s: 50.0                # per linear axis
    max_speed_deg_s: 30.0               # per rotary axis
    near_reference_mm: 20.0             # tip this close to the reference: near the cameras
    near_speed_mm_s: 20.0
    near_speed_deg_s: 20.0
    approach_clearance_mm: 10.0         # first approach: pre-pose this far above, then down
    descent_speed_mm_s: 5.0
