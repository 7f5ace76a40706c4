# the tip shapes real tools have, one library, one mounted by name (`mounted:`).
# Every tool here is a sphere of tip_radius_mm meeting its body: a tangent cone of any half
# angle (pencil, cone3, cone30, needle), a cylinder, a ball on a thin stem (ball025, ball15),
# a wide body, a worn flat and an out-of-round tip. Used by benchmarks/vision.py --sweep and
# benchmarks/calibration.py --shapes tip-shapes.
seed: 21
time_scale: 20.0
robot:
  home: {z: 120.0}
tools:
  pencil:            # the issue's case: 0.74 mm ball into a 10 deg cone to 1.3 mm
    tool_id: 1
    true_tcp_mm: [0.12, -0.08, -120.4]
    tip_radius_mm: 0.74
    body: pencil
  cone3:
    tool_id: 2
    true_tcp_mm: [-0.2, 0.15, -119.7]
    tip_radius_mm: 0.5
    body: cone
    cone_half_angle_deg: 3.0
    body_radius_mm: 0.8
  cone30:
    tool_id: 3
    true_tcp_mm: [0.25, 0.1, -120.6]
    tip_radius_mm: 0.4
    body: cone
    cone_half_angle_deg: 30.0
    body_radius_mm: 2.0
  needle:
    tool_id: 4
    true_tcp_mm: [-0.1, -0.3, -119.5]
    tip_radius_mm: 0.25
    body: needle
    cone_half_angle_deg: 5.0
    body_radius_mm: 0.5
  cylinder:
    tool_id: 5
    true_tcp_mm: [0.3, -0.15, -120.9]
    tip_radius_mm: 0.6
    body: cylinder
  ball025:           # a 0.25 mm ball on a 0.1 mm stem
    tool_id: 6
    true_tcp_mm: [0.05, 0.2, -120.2]
    tip_radius_mm: 0.25
    body: stylus
    body_radius_mm: 0.1
  ball15:            # a 1.5 mm ball on a 0.6 mm stem
    tool_id: 7
    true_tcp_mm: [-0.15, 0.05, -119.8]
    tip_radius_mm: 1.5
    body: stylus
    body_radius_mm: 0.6
  wide:              # a 0.5 mm tip into a 25 deg cone to a 3 mm body
    tool_id: 8
    true_tcp_mm: [0.2, 0.2, -120.3]
    tip_radius_mm: 0.5
    body: cone
    cone_half_angle_deg: 25.0
    body_radius_mm: 3.0
  worn:              # a pencil worn flat by 0.03 mm
    tool_id: 9
    true_tcp_mm: [-0.25, -0.1, -120.5]
    tip_radius_mm: 0.6
    body: pencil
    wear_flat_mm: 0.03
  oval:              # an out-of-round tip (0.1 %), skewed 30 deg
    tool_id: 10
    true_tcp_mm: [0.1, 0.3, -119.6]
    tip_radius_mm: 0.5
    body: cone
    cone_half_angle_deg: 15.0
    asymmetry: 0.001
    asymmetry_angle_deg: 30.0
mounted: pencil
