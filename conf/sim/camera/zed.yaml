# Stereolabs ZED at 672x376 per eye (its VGA mode), mounted on the car.
# Every number is checked on load (finite, in range): the limits are in docs/deploy.md.
name: zed
width: 672
height: 376
hfov_deg: 90             # horizontal field of view
baseline: 0.12           # m between the two optical centres
mount_x: 0.40            # m ahead of the rear axle
mount_height: 0.30       # m above the floor
pitch_deg: 12            # tilted down
frame_rate: 15           # Hz (the ZED runs 15/30/60/100 fps at VGA)
max_distance: 25.0       # m, cones further away are not drawn
near: 0.12               # m, cones closer than this to the lens are not drawn
floor_rgb: [128, 124, 118]      # concrete
floor_far_rgb: [150, 147, 142]  # towards the horizon
sky_rgb: [196, 202, 210]        # walls / sky above the horizon
sky_top_rgb: [170, 178, 190]
antialias: true
randomize:               # domain randomization (used when randomize=true), seeded
  brightness: 0.25       # per-lap gain in [1-b, 1+b]
  cone_jitter: 18        # per-cone RGB offset, +- this many levels
  noise_sigma: 4.0       # sensor noise, levels (per frame)
  floor_texture: 14      # amplitude of the floor's texture, levels (0 = plain floor)
  horizon_jitter_deg: 0.6  # per-lap pitch error of the mount
