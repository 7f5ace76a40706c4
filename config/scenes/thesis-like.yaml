# A thesis-like cell: per-pose LSQ errors in the range the thesis reports for
# its real cell (Table 4: mean 36-138 um, max 95-375 um per calibration). The error is mostly
# in the rotary axes and is not seen by the encoders (0.06 deg per move, 0.03 deg backlash:
# ~0.1 mm at a 120 mm tool), with a 10 um command step, 3 um unobserved linear error, 4 um
# linear backlash and 5 um/min thermal drift. The cameras are the default ones.
#
# The default quality gate (quality.max_u95_mm 0.05) REFUSES a calibration on this cell with
# error 403: its 95 % bound on the TCP error is ~0.1 mm. That is the point: a process that
# can live with that raises quality.max_u95_mm (benchmarks/uncertainty.py does, to measure
# whether the bound is honest).

seed: 20261214          # every random draw (robot repeatability, image noise, dust)
time_scale: 1.0         # simulated s per wall-clock s (tests use scenes/fast.yaml: 20)

reference_mm: [0.0, 0.0, 0.0]   # where the two camera views cross (image centres), base frame

robot:
  home: {x: 0.0, y: 0.0, z: 120.0}   # power-on position: the nominal tip at the reference
  limits:                            # joint limits; a target outside: Modbus exception 03
    lower: {x: -200.0, y: -200.0, z: -200.0, azimuth: -360.0, tilt: -1.0}
    upper: {x: 200.0, y: 200.0, z: 200.0, azimuth: 360.0, tilt: 61.0}
  max_speed_mm_s: 50.0     # linear axes at speed fraction 1
  max_speed_deg_s: 30.0    # azimuth and tilt at speed fraction 1
  accel_mm_s2: 200.0
  accel_deg_s2: 120.0
  time_per_move_s: 0.0     # > 0: every move takes this long instead (benchmarks use 0.3)
  settle_s: 0.2            # in-position this long after the axes arrive
  repeatability_mm: 0.001  # 1-sigma positioning noise per linear axis (1 um)
  repeatability_deg: 0.001 # 1-sigma positioning noise per rotary axis
  command_resolution_mm: 0.01     # targets are rounded to 10 um (the thesis' robot moved in 10 um steps)
  command_resolution_deg: 0.001
  encoder_resolution_mm: 0.0001   # reported joints are the true ones rounded to 0.1 um
  encoder_resolution_deg: 0.0001
  unobserved_repeatability_mm: 0.003   # per-move error of x, y, z the encoders do not see
  unobserved_repeatability_deg: 0.06   # per-move error of azimuth, tilt: ~0.1 mm at the tip
  backlash_mm: 0.004                   # full play of x, y, z (depends on the approach direction)
  backlash_deg: 0.03                   # full play of azimuth and tilt
  thermal_drift_um_per_min: 5.0        # the flange grows along thermal_drift_direction
  thermal_drift_direction: [0.0, 0.0, 1.0]
  geometry: {}             # the ideal robot; see scenes/offsets.yaml for kinematic offsets
  faults: {}               # none; see scenes/robot-faults.yaml

tool:                      # the mounted tool
  name: stylus 1 mm
  tool_id: 1               # the daemon's tool 1 (nominal TCP (0, 0, -120) mm)
  true_tcp_mm: [0.23, -0.17, -120.62]   # 0.29 mm across and 0.62 mm along off the nominal
  tip_radius_mm: 0.5       # a 1 mm ball
  body: stylus             # ball on a thin stem (stylus | cone | cylinder | needle)
  body_radius_mm: 0.25
  wear_flat_mm: 0.0
  asymmetry: 0.001         # 0.1 % (0.5 um) out of round: a good ball

cameras:
  imaging:                 # common to both cameras
    blur_sigma_px: 1.2     # optical PSF
    noise_sigma_grey: 2.0  # total noise at the background level
    read_noise_grey: 1.0
    vignetting: 0.06       # 6 % darker in the corners
    background_grey: 225.0 # backlight
    tool_grey: 20.0        # the silhouette
    dust_count: 30         # fixed dust on the optics (a different pattern per camera)
    dust_sigma_px: [1.5, 4.0]
    dust_depth: 0.35
    second_object: false   # a large dark fixture in the lower left
  x:                       # looks along robot y: image x follows +z, image y follows +x
    width_px: 2448
    height_px: 2048
    ppmm: 359.95           # nominal 359.774
    misalignment_deg: [0.3, 0.45, -0.25]   # about base x, y, z off the nominal axes
    image_y_sign: 1
    exposure_us: 2000.0
  y:                       # looks along robot x: image x follows +z, image y follows +y
    width_px: 2448
    height_px: 2048
    ppmm: 359.52
    misalignment_deg: [-0.35, 0.2, 0.4]
    image_y_sign: 1
    exposure_us: 2000.0
    imaging:
      vignetting: 0.08     # this camera's lens falls off a little more

camera_faults: []          # none; see scenes/camera-faults.yaml
