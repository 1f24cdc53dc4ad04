# A cone track with a fork (issue 30, the paper's Figure 2): on the bottom straight the lane splits around
# an island into two routes that rejoin 9.2 m on, each a driving task of its own:
#   - route `straight`: a straightaway (zone 1) along the island's right side (driving counter-clockwise);
#   - route `swerve`: a swerve (zone 2) out to the left and back, 2.1 m to the side at its widest.
# The loop, driven counter-clockwise as written (the simulator also drives it reversed, cw), from the start
# line in the middle of the top straight: the chicane (zone 5) as the top-left corner, the left straight, a
# gradual turn (zone 4) onto the bottom straight and the fork, a second gradual turn, the right straight, a
# tight turn (zone 3) and back along the top straight. The start line lies half a lap from the fork, so that
# in both directions each recorded lap holds the fork's approach, the split and the merge (a servant's
# history and its zone margin never reach across two lap files there).
# Every combination of routes is checked as a loop of its own (closure, no crossing, lanes apart); the cones
# of both routes are drawn, less those that would stand in the other route's lane (docs/tracks.md#forks).
# Lap: 56.4 m of centreline by the straight route, 57.6 m by the swerve.
name: fork
lane_width: 1.4
cone_spacing: 0.7
cone_radius: 0.06
cone_height: 0.18
cone_colors: [[255, 122, 0], [214, 72, 18]]
cone_pattern: side
start: {x: 8.508818586, y: 10.425103856, heading_deg: 180.0}   # the middle of the top straight
segments:
  - {zone: straightaway, straight: 7.083714731, name: top}
  - {zone: chicane, arc: {radius: 1.6, angle_deg: 70}}
  - {zone: chicane, arc: {radius: 1.6, angle_deg: -50}}
  - {zone: chicane, arc: {radius: 1.6, angle_deg: 50}}
  - {zone: chicane, arc: {radius: 1.6, angle_deg: -50}}
  - {zone: chicane, arc: {radius: 1.6, angle_deg: 70}}
  - {zone: straightaway, straight: 1.0}
  - {zone: gradual_turn, arc: {radius: 4.0, angle_deg: 90}}
  - {zone: straightaway, straight: 2.0}
  - fork:
      name: island
      routes:
        straight:
          - {zone: straightaway, straight: 9.192533317}
        swerve:                      # 4 x 3 m x sin 50 deg = 9.1925 m along, 2 x 3 m x (1 - cos 50 deg) aside
          - {zone: swerve, arc: {radius: 3.0, angle_deg: 50}}
          - {zone: swerve, arc: {radius: 3.0, angle_deg: -50}}
          - {zone: swerve, arc: {radius: 3.0, angle_deg: -50}}
          - {zone: swerve, arc: {radius: 3.0, angle_deg: 50}}
  - {zone: straightaway, straight: 2.0}
  - {zone: gradual_turn, arc: {radius: 4.0, angle_deg: 90}}
  - {zone: straightaway, straight: 4.825103856}
  - {zone: tight_turn, arc: {radius: 1.6, angle_deg: 90}}
  - {zone: straightaway, straight: 7.083714731}
