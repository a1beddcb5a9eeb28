# The paper's Fig. 2 (Section V-A): source tracking among obstacles, as a ROS 2 parameter file.
# A gas tank car moves randomly and leaks gas at a constant rate; it drives through the
# corridor between two large disk obstacles. A few nodes stand at both ends of the corridor.
# Paper values: r_c = 30 m, dt = 1 s, safe distance 3 m. The rest is chosen and documented here.
/**:
  ros__parameters:
    use_sim_time: true
    target_kind: source
    dt: 1.0                 # s, paper
    comm_radius: 30.0       # m, paper
    safe_distance: 3.0      # m, paper: delta_3 of eq. (19)
    max_speed: 3.0          # m/s, as in the paper's Section V-B
    beta: 0.001             # paper (Section V-B)
    alpha: 1.0
    mass: 1.0
    stretch_start: 0.8
    sensing_radius: 10.0    # m: the sensing region s_i of eq. (26), and of `visible`
    noise_var: 0.05         # density-noise variance (density units squared)
    source_rate: 100.0      # mass/s leaked by the car
    diffusion: 1.0          # sigma of eq. (22), m^2/s
    plume_cell: 2.0         # m: two sub-steps per step (sigma dt_s / dq^2 = 1/8)
    wind: [0.0, 0.0]        # no wind, as in the paper
    model_puffs: 60         # the node's plume model covers the last 60 s of emission
    model_rel_error: 0.3
    source_particles: 5000  # the node's source filter (a particle filter, core/source.py); 5000
                            # met both Fig. 2 targets on 9 of seeds 11-30, 2000 on 4
    quality_amplitude: 10.0 # a of the point sensing model in Q(eta, q) of eq. (24); chosen
                            # on seeds 6-10 (1, 3, 10, 30 tried), not on the seeds 1-5 reported
    information_weight: 0.1 # beyond the paper: the information term in Q (core/source.py);
                            # chosen on seeds 11-30 (0.03: both targets on 11, 0.1: on 12)
    neighbour_mix: 0.1      # beyond the paper: prior share a node's filter keeps near a
                            # neighbour's track that contradicts its own (core/source.py,
                            # mix_in_hypothesis); set once, not tuned
    still_switch: 0.05      # beyond the paper: per step, a source hypothesis switches between
                            # still and moving with this probability (core/source.py,
                            # predict_particles); 0: constant velocity alone, under which a
                            # source that stands is lost (README). With 0.05 a node can hold
                            # a narrow still track on the car's old trail (seed 19: 111 m
                            # off); the world's network_estimate consensus passes over it
    wake_spread: 2.0        # beyond the paper: active nodes also wake idle neighbours 2 sd of the
                            # estimate's major axis beyond wake_radius (a lone node's early track
                            # is broad); set once (2 sd), checked on seeds 31-50, not tuned
    gas_threshold: 0.5      # a node detects the gas at density 0.5 (2.2 noise sd: noise alone
                            # passes it in 1.3 % of the readings)
    accel_psd: 0.1          # m^2/s^3: the car turns slowly (0.15 rad sd per step at 1.5 m/s)
    speed_prior_sd: 2.0     # m/s
    wake_radius: 15.0       # m
    release_radius: 25.0    # m
    lost_variance: 100.0    # m^2
    min_detections: 1       # the car starts near one node
    iekf_iterations: 3
    range_sensor: true      # every node gets a LaserScan each step
    obstacle_margin: 0.5    # m: hard clearance from every scan point
    obstacle_max_speed: 0.0 # the obstacles stand still
    field: [0.0, 0.0, 200.0, 100.0]
    mobile: true
    idle_return: false
world:
  ros__parameters:
    nodes: 10
    steps: 100
    seed: 1
    layout: positions
    # west end of the corridor (5 nodes), east end (5 nodes); (84, 50) and (112, 50) link them
    positions: [46.0, 50.0, 58.0, 38.0, 58.0, 62.0, 70.0, 50.0, 84.0, 50.0,
                112.0, 50.0, 126.0, 50.0, 138.0, 38.0, 138.0, 62.0, 150.0, 50.0]
    obstacles: "disk(100, 80, 22); disk(100, 20, 22)"   # the corridor: y in [42, 58] at x = 100
    scan_beams: 360
    scan_range: 9.0         # m: 3 safe distances
    target_start: [40.0, 50.0]
    target_speed: 1.5       # m/s: the car, slower than the nodes
    target_heading_deg: 0.0
    target_turn_sd: 0.15    # rad per step: the random part of the car's motion
    target_path: [100.0, 50.0, 185.0, 50.0]   # the road through the corridor
    target_path_gain: 0.2
    target_clearance: 3.0   # m
    source_burn_in_steps: 10
    network_estimate: consensus  # the narrowest of the tracks that agree with the most others
    consensus_radius: 5.0   # m: half the sensing radius; set once, not tuned
    density_every: 10
    step_deadline_s: 30.0   # s: generous; an active node step takes 76 ms of CPU (median, seed 2)
    step_period_s: 0.0      # s: 0 lockstep; > 0 real time, a step every step_period_s
    startup_timeout_s: 120.0
