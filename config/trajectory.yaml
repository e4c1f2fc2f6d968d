# Default reference trajectory of redpar_ros (see docs: the reference robot,
# "The default trajectory", and the paper's Sec. IV, Fig. 4-5).
#
# Format (read by redpar_ros.trajectory.Trajectory.from_yaml; SI units, m, rad, s,
# unless a key ends in _deg):
#   start: {position: [x, y], heading: rad | heading_deg: deg}   pose of E at rest, t = 0
#   speed: 0.2                 cruise path speed V [m/s]
#   ramp_time: 0.5             each of the start and stop ramps [s]; speed
#                              V sin^2(pi t / (2 T_r)) from rest, mirrored at the end
#   tangent_tolerance: 1e-3    allowed heading jump at a junction [rad] (absolute segments)
#   position_tolerance: 1e-4   allowed gap at a junction [m] ('from' points)
#   sampling_period: 0.001     dt [s], optional
#   psi: {type: sine, amplitude: A, cycles: c, offset: o}   psi(s) = o + A sin(2 pi c s / L)
#        or {type: constant, value: v}
#   segments: list, numbered from 0 in error messages:
#     {type: line, length: L}                 relative, along the current heading
#     {type: arc, radius: r, angle: a}        relative, signed angle: + CCW (left), - CW
#     {type: line, to: [x, y]}                absolute end point (tangency is checked)
#     {type: arc, center: [cx, cy], angle: a} absolute centre (tangency is checked)
#     any segment may add from: [x, y], checked against the previous end point.
#
# This path: a lead-in line (moving -x), a CCW loop (r = 0.042 m, 270 deg) that
# ends at the origin heading +y, where the curvature reverses into a CW loop
# (r = 0.033 m, 270 deg), and a lead-out line (moving -x) that crosses the first
# loop. Junctions: line-arc, arc-arc (CCW -> CW) and arc-line. Length 0.578 m;
# duration L / V + T_r = 3.39 s (ramps 0-0.5 s and 2.89-3.39 s); max |E| = 0.087 m
# (at the end point), max |psi| = 0.08 rad; centripetal accelerations V^2 / r =
# 0.95 and 1.21 m/s^2; minimum-norm torques of the reference robot <= 1.5 N m.
start:
  position: [0.07, 0.042]
  heading_deg: 180.0                  # moving in -x
speed: 0.2
ramp_time: 0.5
tangent_tolerance: 1.0e-3
position_tolerance: 1.0e-4
sampling_period: 0.001
psi: {type: sine, amplitude: 0.08, cycles: 1.0, offset: 0.0}
segments:
  # to the top of the CCW loop, (-0.042, 0.042)
  - {type: line, length: 0.112}
  # CCW about (-0.042, 0); ends at the origin heading +y
  - {type: arc, radius: 0.042, angle_deg: 270.0}
  # curvature reverses: CW about (0.033, 0); ends at (0.033, -0.033) heading -x
  - {type: arc, radius: 0.033, angle_deg: -270.0}
  # lead-out, crossing the first loop, to (-0.08, -0.033)
  - {type: line, length: 0.113}
