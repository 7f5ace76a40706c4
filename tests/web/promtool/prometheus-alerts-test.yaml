# promtool unit tests of config/monitoring/prometheus-alerts.yaml (run by
# tests/web/test_alert_rules.py: `promtool test rules` of Debian's prometheus package).
rule_files:
  - ../../../config/monitoring/prometheus-alerts.yaml
evaluation_interval: 1m
tests:
  - interval: 1m
    input_series:
      - series: 'up{job="pivotd", instance="c1:8020"}'
        values: '1 1 0 0 0 0'
      - series: 'pivotd_last_result_code{instance="c1:8020", cell="c1", tool="1", job_type="verify"}'
        values: '0 0 305 305 305 305'
      - series: 'pivotd_last_result_code{instance="c1:8020", cell="c1", tool="2", job_type="pivot-calibration"}'
        values: '0 0 0 403 403 403'
      - series: 'pivotd_jobs_total{instance="c1:8020", cell="c1", tool="1", job_type="verify", code="305"}'
        values: '1 2 3 4 5 6'
      - series: 'pivotd_jobs_total{instance="c1:8020", cell="c1", tool="1", job_type="verify", code="0"}'
        values: '1 2 3 4 5 6'
      - series: 'pivotd_tcp_change_meters{instance="c1:8020", cell="c1", tool="1"}'
        values: '5e-6 5e-6 25e-6 25e-6 25e-6 25e-6'
      - series: 'pivotd_tcp_u95_meters{instance="c1:8020", cell="c1", tool="1"}'
        values: '45e-6x5'
      - series: 'pivotd_tcp_u95_meters{instance="c1:8020", cell="c1", tool="2"}'
        values: '10e-6x5'
      - series: 'pivotd_quality_max_u95_meters{instance="c1:8020", cell="c1"}'
        values: '50e-6x5'
      - series: 'pivotd_plc_watchdog_trips_total{instance="c1:8020", cell="c1"}'
        values: '0 0 0 1 1 1'
      - series: 'pivotd_plc_watchdog_tripped{instance="c1:8020", cell="c1"}'
        values: '0 0 0 1 0 0'
      - series: 'pivotd_robot_up{instance="c1:8020", cell="c1"}'
        values: '1 1 0 0 0 0'
      - series: 'pivotd_camera_ok{instance="c1:8020", cell="c1", camera="x"}'
        values: '1x5'
      - series: 'pivotd_camera_ok{instance="c1:8020", cell="c1", camera="y"}'
        values: '1 1 1 0 0 0'
    alert_rule_test:
      - eval_time: 1m
        alertname: PivotdDown
        exp_alerts: []
      - eval_time: 5m
        alertname: PivotdDown
        exp_alerts:
          - exp_labels: {severity: critical, job: pivotd, instance: "c1:8020"}
            exp_annotations:
              summary: "pivotd on c1:8020 is not answering /metrics"
              description: "No scrape for 2 minutes: the daemon, its host or the network is down."
      - eval_time: 1m
        alertname: PivotdJobFailed
        exp_alerts: []
      - eval_time: 2m
        alertname: PivotdJobFailed
        exp_alerts:
          - exp_labels: {severity: warning, instance: "c1:8020", cell: c1, tool: "1", job_type: verify}
            exp_annotations:
              summary: "c1 tool 1: last verify failed with error 305"
              description: "docs/error-codes.md explains the code; `pivotd status` on the cell shows the job's message."
      - eval_time: 5m
        alertname: PivotdRepeatedFailures
        exp_alerts:
          - exp_labels: {severity: critical, instance: "c1:8020", cell: c1, tool: "1"}
            exp_annotations:
              summary: "c1 tool 1: 6 failed jobs in the last hour"
      - eval_time: 1m
        alertname: PivotdTcpChanged
        exp_alerts: []
      - eval_time: 2m
        alertname: PivotdTcpChanged
        exp_alerts:
          - exp_labels: {severity: warning, instance: "c1:8020", cell: c1, tool: "1"}
            exp_annotations:
              summary: "c1 tool 1: TCP moved by 25um since the calibration before"
              description: "More than 20 um between two good pivot calibrations: a bent or re-mounted tool, or a loose fixture."
      - eval_time: 2m
        alertname: PivotdU95OverGate
        exp_alerts: []
      - eval_time: 3m
        alertname: PivotdU95OverGate
        exp_alerts:
          - exp_labels: {severity: warning, instance: "c1:8020", cell: c1, tool: "2", job_type: pivot-calibration}
            exp_annotations:
              summary: "c1 tool 2: the last pivot calibration was refused by the quality gate (u95 over calibration.quality.max_u95_mm)"
      - eval_time: 1m
        alertname: PivotdU95NearGate
        exp_alerts:
          - exp_labels: {severity: info, instance: "c1:8020", cell: c1, tool: "1"}
            exp_annotations:
              summary: "c1 tool 1: u95 45um is above 80 % of the quality gate"
              description: "The cell is getting worse (robot repeatability, backlash, camera focus) before calibrations start to fail."
      - eval_time: 2m
        alertname: PivotdPlcWatchdogTripped
        exp_alerts: []
      - eval_time: 5m
        alertname: PivotdPlcWatchdogTripped
        exp_alerts:
          - exp_labels: {severity: warning, instance: "c1:8020", cell: c1}
            exp_annotations:
              summary: "c1: the PLC heartbeat watchdog tripped (PLC program stopped or link lost)"
      - eval_time: 2m
        alertname: PivotdRobotDown
        exp_alerts: []
      - eval_time: 3m
        alertname: PivotdRobotDown
        exp_alerts:
          - exp_labels: {severity: critical, instance: "c1:8020", cell: c1}
            exp_annotations:
              summary: "c1: the robot is not reachable, faulted or e-stopped"
      - eval_time: 4m
        alertname: PivotdCameraDown
        exp_alerts:
          - exp_labels: {severity: critical, instance: "c1:8020", cell: c1, camera: "y"}
            exp_annotations:
              summary: "c1: camera y is closed or lost"

  - interval: 1h
    input_series:
      - series: 'pivotd_last_good_calibration_timestamp_seconds{instance="c1:8020", cell="c1", tool="1"}'
        values: '0x30'
      - series: 'pivotd_last_good_calibration_timestamp_seconds{instance="c1:8020", cell="c1", tool="2"}'
        values: '72000x30'
    alert_rule_test:
      - eval_time: 23h
        alertname: PivotdNoCalibration
        exp_alerts: []
      - eval_time: 25h
        alertname: PivotdNoCalibration
        exp_alerts:
          - exp_labels: {severity: warning, instance: "c1:8020", cell: c1, tool: "1"}
            exp_annotations:
              summary: "c1 tool 1: no good pivot calibration for 1d 1h 0m 0s"
              description: "Edit 24 * 3600 to the calibration interval of the process."
