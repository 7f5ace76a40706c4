# Prometheus alerting rules for a fleet of pivotd cells (docs/fleet.md, "Alerts").
# Load with `rule_files: [/path/to/prometheus-alerts.yaml]`; the scrape job of the daemons'
# /metrics is assumed to be named "pivotd" (PivotdDown). Lengths are metres (Prometheus' base
# unit: 20e-6 is 20 um). Edit the thresholds to the cell's process, not the other way round.
# Tested with `promtool test rules` (tests/web/test_alert_rules.py).
groups:
  - name: pivotd
    rules:
      - alert: PivotdDown
        expr: up{job="pivotd"} == 0
        for: 2m
        labels: {severity: critical}
        annotations:
          summary: "pivotd on {{ $labels.instance }} is not answering /metrics"
          description: "No scrape for 2 minutes: the daemon, its host or the network is down."

      - alert: PivotdJobFailed
        expr: pivotd_last_result_code != 0
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.cell }} tool {{ $labels.tool }}: last {{ $labels.job_type }} failed with error {{ $value }}"
          description: "docs/error-codes.md explains the code; `pivotd status` on the cell shows the job's message."

      - alert: PivotdRepeatedFailures
        expr: sum by (instance, cell, tool) (increase(pivotd_jobs_total{code!="0"}[1h])) >= 3
        labels: {severity: critical}
        annotations:
          summary: "{{ $labels.cell }} tool {{ $labels.tool }}: {{ $value }} failed jobs in the last hour"

      - alert: PivotdTcpChanged
        expr: pivotd_tcp_change_meters > 20e-6
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.cell }} tool {{ $labels.tool }}: TCP moved by {{ $value | humanize }}m since the calibration before"
          description: "More than 20 um between two good pivot calibrations: a bent or re-mounted tool, or a loose fixture."

      - alert: PivotdU95OverGate
        expr: pivotd_last_result_code{job_type="pivot-calibration"} == 403
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.cell }} tool {{ $labels.tool }}: the last pivot calibration was refused by the quality gate (u95 over calibration.quality.max_u95_mm)"

      - alert: PivotdU95NearGate
        expr: pivotd_tcp_u95_meters > on (instance) group_left () (0.8 * pivotd_quality_max_u95_meters)
        labels: {severity: info}
        annotations:
          summary: "{{ $labels.cell }} tool {{ $labels.tool }}: u95 {{ $value | humanize }}m is above 80 % of the quality gate"
          description: "The cell is getting worse (robot repeatability, backlash, camera focus) before calibrations start to fail."

      - alert: PivotdPlcWatchdogTripped
        expr: increase(pivotd_plc_watchdog_trips_total[10m]) > 0 or pivotd_plc_watchdog_tripped == 1
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.cell }}: the PLC heartbeat watchdog tripped (PLC program stopped or link lost)"

      - alert: PivotdRobotDown
        expr: pivotd_robot_up == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "{{ $labels.cell }}: the robot is not reachable, faulted or e-stopped"

      - alert: PivotdCameraDown
        expr: pivotd_camera_ok == 0
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "{{ $labels.cell }}: camera {{ $labels.camera }} is closed or lost"

      - alert: PivotdNoCalibration
        expr: time() - pivotd_last_good_calibration_timestamp_seconds > 24 * 3600
        labels: {severity: warning}
        annotations:
          summary: "{{ $labels.cell }} tool {{ $labels.tool }}: no good pivot calibration for {{ $value | humanizeDuration }}"
          description: "Edit 24 * 3600 to the calibration interval of the process."
