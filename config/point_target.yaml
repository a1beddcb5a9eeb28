# Point-target tracking (paper Sections II and III-A), as a ROS 2 parameter file.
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
    turn_sd: 0.3            # rad per step: the filter predicts a target that turns by
                            # N(0, 0.3^2) per step at constant speed (the world's motion), with
                            # the exact moments of that turn (estimation.turn_prediction)
    accel_psd: 0.0          # m^2/s^3: no white-noise acceleration on top of the turn model
                            # (chosen by pooled NEES over seeds 1-40 among
                            # 0/0.001/0.003/0.005/0.01/0.02/0.05, see docs/RESULTS.md; the paper's
                            # isotropic W alone needed 3)
    speed_prior_sd: 5.0     # m/s
    wake_radius: 25.0       # m: = sensing_radius
    release_radius: 35.0    # m: sensing_radius + 10 m
    lost_variance: 100.0    # m^2: a position spread of about 7 m per axis
    min_detections: 2
    measurement_update: grid  # grid: posterior moments on a zooming position grid (beyond the
                            # paper); iekf: eq. 12 linearised
    grid_ranges: false      # true: the grid update also uses the sensing-range limits and
                            # the silences, information the PCRLB does not count
    cell_average: per_sensor  # per_sensor: the grid update averages each amplitude likelihood
                            # over its cell on its own; joint: all of them together, to second
                            # order (docs/RESULTS.md sec. 4, sensors at one place)
    iekf_iterations: 3      # relinearisations of the iekf update
    neighbour_mix: 0.5      # a track that an active neighbour's contradicts first becomes
                            # their mixture, half each, so that the readings choose (beyond
                            # the paper; 0 turns it off; docs/RESULTS.md sec. 4)
    field: [0.0, 0.0, 120.0, 120.0]
    mobile: true
    idle_return: false      # true: idle nodes return home (beyond the paper, which keeps them still)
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
    step_deadline_s: 2.0
    step_period_s: 0.0      # s: 0 lockstep; > 0 real time, a step every step_period_s
    startup_timeout_s: 120.0
