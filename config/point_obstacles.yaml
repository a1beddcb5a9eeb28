# Point-target tracking among obstacles (paper Sections III-A and III-B), as a ROS 2 parameter
# file: config/point_target.yaml with disks and polygons (convex and not), one of them moving.
# `/**` is shared by every sensor node and the world; `world` is the world node's own.
# Paper values: r_c = 30 m, dt = 1 s, target speed 5 m/s, node speed limit 3 m/s, beta = 0.001.
/**:
  ros__parameters:
    use_sim_time: true
    dt: 1.0                 # s, paper
    comm_radius: 30.0       # m, paper
    max_speed: 3.0          # m/s, paper
    beta: 0.001             # paper
    sensing_radius: 25.0    # m: every point of the field lies within range of a node, most of two or more
    amplitude: 100.0        # z = 100 / d: amplitude 4 at the edge of the sensing range
    noise_var: 0.1          # sensing-noise variance |v| (amplitude units squared)
    alpha: 1.0
    mass: 1.0               # kg
    stretch_start: 0.8      # phi starts to fall at 0.8 r_c
    accel_psd: 3.0          # m^2/s^3: a 5 m/s target turning N(0, 0.3^2) rad per step gains a
                            # velocity increment of sd 1.5 m/s that acts over the whole step;
                            # W then has velocity variance 3 and position variance 1 per step
    speed_prior_sd: 5.0     # m/s
    wake_radius: 25.0       # m: = sensing_radius
    release_radius: 35.0    # m: sensing_radius + 10 m
    lost_variance: 100.0    # m^2: a position spread of about 7 m per axis
    min_detections: 2
    iekf_iterations: 3
    field: [0.0, 0.0, 120.0, 120.0]
    mobile: true
    idle_return: false      # true: idle nodes return home (beyond the paper, which keeps them still)
    range_sensor: true      # every node gets a LaserScan each step
    safe_distance: 3.0      # m, delta_3 of eq. (19), as in the paper's Fig. 2
    obstacle_margin: 0.5    # m: hard clearance from every scan point
    obstacle_max_speed: 0.5 # m/s: the moving disk's speed
world:
  ros__parameters:
    nodes: 25               # 5 x 5 grid, 25 m apart, from (10, 10) to (110, 110)
    steps: 200
    seed: 1
    layout: grid
    layout_spacing: 25.0
    layout_origin: [10.0, 10.0]
    target_start: [60.0, 60.0]
    target_speed: 5.0       # m/s, paper
    target_heading_deg: 30.0
    target_turn_sd: 0.3     # rad per step
    target_clearance: 2.0   # m: the target reflects off the obstacles
    # a disk, a concave polygon (a notch), a triangle and a disk going north and back at 0.5 m/s
    obstacles: "disk(47, 47, 6); polygon(68, 14, 80, 14, 80, 28, 74, 21, 68, 28);
                polygon(16, 66, 28, 70, 20, 80); disk(97, 72, 5) path(0.5, 0, 20)"
    scan_beams: 360
    scan_range: 9.0         # m: 3 safe distances
    step_deadline_s: 2.0
    step_period_s: 0.0      # s: 0 lockstep; > 0 real time, a step every step_period_s
    startup_timeout_s: 120.0
