# The paper's five-zone cone track ("Data Labeling and the Five Zone Track"), at the scale of a 1/6 RC car.
# Every number is checked on load (finite, in range): the limits are in docs/deploy.md.
#
# Shape: an L-shaped horseshoe, driven here counter-clockwise (the simulator also drives it reversed, cw).
#   - bottom arm (heading east): straightaway (zone 1), a swerve (zone 2) connecting it to a second
#     straightaway (zone 1);
#   - outer corner: the chicane (zone 5), five alternating tight arcs (left-right-left-right-left);
#   - right arm (heading north): a long straightaway (zone 1);
#   - the tip of the right arm: a tight 180 deg turn (zone 3) at the entry of ...
#   - ... the gradual turn (zone 4): the inner corner of the L, in the centre of the track, a 90 deg arc
#     of 9.5 m radius that turns against the loop's sense;
#   - the tip of the bottom arm: the tight 180 deg turn (zone 3) at the exit of zone 4, back onto the
#     bottom straightaway and the start line.
# In the tight turns the camera sweeps across the other arm, so cones of other parts of the track come
# into view (the paper's Zone 3 "false route alternatives").
# Lap: ~46 m of centreline, ~460 frames at 15 fps with the zoo's per-zone throttles.
name: five_zone
lane_width: 1.4          # m between the two cone rows
cone_spacing: 0.7        # m between cones along each row
cone_radius: 0.06        # m, base of a 7-inch cone
cone_height: 0.18        # m, 7-inch cones
cone_colors: [[255, 122, 0], [214, 72, 18]]   # two shades of orange (RGB)
cone_pattern: side       # one shade per cone row (outer row / inner row)
start: {x: 0.0, y: 0.0, heading_deg: 0.0}
segments:
  - {zone: 1, straight: 1.8}
  - {zone: 2, arc: {radius: 1.6, angle_deg: -40}}    # swerve: right ...
  - {zone: 2, arc: {radius: 1.6, angle_deg: 40}}     # ... and left again, 0.7 m to the side
  - {zone: 1, straight: 1.8}
  - {zone: 5, arc: {radius: 1.6, angle_deg: 70}}     # chicane
  - {zone: 5, arc: {radius: 1.6, angle_deg: -50}}
  - {zone: 5, arc: {radius: 1.6, angle_deg: 50}}
  - {zone: 5, arc: {radius: 1.6, angle_deg: -50}}
  - {zone: 5, arc: {radius: 1.6, angle_deg: 70}}
  - {zone: 1, straight: 7.6236}
  - {zone: 3, arc: {radius: 1.4, angle_deg: 180}}    # tight turn at the entry of zone 4
  - {zone: 4, arc: {radius: 9.5, angle_deg: -90}}    # gradual turn, centre of the track
  - {zone: 3, arc: {radius: 1.4, angle_deg: 180}}    # tight turn at the exit of zone 4
  - {zone: 1, straight: 1.2180}
