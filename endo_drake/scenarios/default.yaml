# endo-drake default scenario: the numbers of the paper (the paper's; docs/design.md, "Configuration").
# Units are in the field names. Load with endo_drake.scenario.load_scenario("default").
name: default

endoscope:                    # Karl Storz Tipcam1 S 3D ORL
  oblique_angle_deg: 30.0     # camera rotated about the tip's x axis
  camera_offset_m: [0.0, 0.0, 0.0]   # p^t_c: optical centre in the shaft tip frame {t}
  shaft_diameter_mm: 4.0      # the simulated scope's shaft
  stereo_baseline_mm: 1.6     # between the left and right optical centres
  field_of_view_deg: 120.0    # as in the paper's servo simulation

camera:                       # Image1 S D3-LINK -> Epiphan DVI2PCIe Duo framegrabber
  width_px: 1920
  height_px: 1080
  frame_rate_hz: 60.0
  localization_size_px: 256   # segmentation and localization image
  stereo_window_px: 64        # NCC window at 1080p (scaled with the images)
  stereo_consistency: 0.0     # > 0: refuse a disparity whose silhouette and tool-only
                              # matches differ by more than this fraction (ours); 0: off
  stereo_shrink_window: false # true: a masked window the tool fills too little of shrinks
                              # about the tip (ours); false: the whole window (paper)
  stereo_min_score: 0.5       # an NCC peak below this is "no clear match": no disparity
  stereo_shaft_diameter_mm: 5.0  # the instruments' shaft (the simulated graspers'); 0: no
                                 # check (paper). Goes with disparity_noise_px 0.5 (2.0 without)
  stereo_shaft_tolerance: 0.3    # refuse a disparity more than this log ratio off the one the
                                 # shaft's width implies (ours)
  stereo_shaft_correction: false # true: correct each disparity for the tool behind the tip
                                 # in its window, by the shaft width's line (ours)
  entering_tips: false        # true: a tool mask's part that only enters the view (a jaw's
                              # end inside the rim) gets a tip (ours); false: none (paper)
  complete_masks: true        # true: grow each part of the segmenter's mask into the pixels
                              # beside it of its colour, not its surround's (ours); false:
                              # the segmenter's mask as it is (paper)

measurement:
  delay_s: 0.34               # 230 ms framegrabber + 110 ms pipeline (GTX Titan X)
  rate_hz: 9.0
  vision_budget_s: 2.0        # wall clock from capture; a frame's vision that takes longer is dropped

servo:
  method: hybrid              # ibvs | ibvs_dc | ibvs_3d | pbvs | hybrid
  gain_per_s: 1.0             # lambda; not given in the paper (ours)
  depth_target_m: 0.08        # z* of s* = (0, 0, z*)
  tip_speed_limit_m_per_s: 0.02
  blend_start: 0.6            # hybrid: PBVS while ||e_n|| >= 0.6 ...
  blend_end: 0.3              # ... 3D IBVS once ||e_n|| <= 0.3

fixture:
  stiffness_n_per_mm: 0.3     # soft virtual fixture tracking the servo trajectory
  roll_stiffness_n_m_per_rad: 2.0    # holds the roll reference (ours)
  joint_damping_n_m_s_per_rad: 0.02  # the joints' light damping while tracking (ours)

hysteresis:
  image_target_fraction: 0.4      # zone A: inner 40 % of the image radius
  image_transition_fraction: 0.2  # zone B: the next 20 %; zone C: the rest
  depth_zone_a_half_width_m: 0.03 # zone A along the view: z* +- 3 cm
  depth_violation_m: 0.05         # zone C beyond 5 cm from z*
  zone_c_sigma: 2.0               # a correction starts on a C the estimate is sure of (ours)
  zone_c_confirmations: 3         # ... on a track with 3 measurements since it (re)started

estimation:                   # tip EKF; noise defaults explained in estimation.EKFNoise
  max_gap_s: 1.0              # the EKF bridges measurement gaps up to 1 s
  velocity_time_constant_s: 2.0   # lambda_s = exp(-dt / 2 s) per step (ours)
  pixel_noise_px: 2.0
  disparity_noise_px: 0.5        # at 1080p; 2.0 before the shaft-width check (ours)
  acceleration_noise_m_s2: 0.03
  position_noise_m_sqrt_s: 0.0005
  maneuver_speed_m_s: 0.02    # outside the gate: re-tested as an abrupt start at this speed
  gate_mahalanobis_sq: 16.266 # chi-square, 3 dof, 99.9 %
  compensate_delay: false     # true: correct the state of the capture time and predict to
                              # now (ours; README "Tip EKF"); false: as of its arrival (paper)
  image_only_updates: false   # true: a tip without disparity corrects the image position
                              # of a running estimate (ours); false: it is left out (paper)

supervision:
  instruments_lost_timeout_s: 10.0   # then the comanipulation fallback
  grab_force_n: 3.0           # the human grabs the scope: comanipulation (ours)
  release_force_n: 1.0        # ... back to AIT after 1 s below this
  release_time_s: 1.0
  initial_target: right       # left | right | between (the paper's users: right hand)
  dominance: 0.5              # w_d: s = (1 - w_d) s_left + w_d s_right
  zoom_step_m: 0.01           # "zoom in" / "zoom out"
  zoom_min_m: 0.03
  zoom_max_m: 0.15
  horizon_enabled: true       # roll keeps the image horizon level (the paper's choice)
  horizon_gain_per_s: 2.0
  horizon_max_rate_rad_s: 0.5
  horizon_up_in_incision: [0.0, -1.0, 0.0]   # "up" in {i}

robot:                        # Haption Virtuose 6D
  peak_force_n: 35.0          # the simulated fixture's tip force saturates here

station:                      # the simulated station (ours: geometry of the scene and the fixture)
  time_step_s: 0.002
  incision_position_m: [0.0, 0.0, 0.25]    # on the trainer's top wall, world z up
  arm_base_position_m: [-0.45, 0.0, 0.25]
  endoscope_length_m: 0.30
  initial_q: [0.0, 0.0, 0.08, 0.0]         # (theta1, theta2, l, roll)
  home_q: [0.0, 0.0, 0.06, 0.0]            # safe overview pose near the incision
  rcm_stiffness_n_per_mm: 5.0              # keeps the shaft through the incision
  tip_acceleration_limit_m_s2: 0.1         # of the reference trajectory
  damping_ratio: 1.0                        # of the fixture, from the arm's effective inertia
  comanipulation_damping: 0.5              # N m s/rad per joint
  render_scale: 0.25                       # 1920x1080 -> 480x270 rendered
  render_cameras: true
  render_truth_images: true                # label + depth images (the closed loop: off)
  closed_loop_render_scale: 0.5            # the closed loop's cameras: 960x540 (stereo)
  vignetting: 0.45                         # brightness 1 - 0.45 r^2 in the content disc
  light_intensity: 1.6                     # the spot light on the scope
  light_cone_deg: 75.0
  light_attenuation_quadratic: 12.0        # 1/m^2
  light_attenuation_constant: 0.3
  light_attenuation_linear: 0.0            # 1/m
  grasper_shaft_rgb: [0.07, 0.07, 0.08]    # black plastic shafts (light grey: steel)
  # Grasper joints (pivot_y, pivot_x, insertion, roll, jaw_a, jaw_b) when the surgeon is off:
  # tips 18 mm left and right of the view's centre at 8 cm (stations.grasper.grasper_q).
  left_grasper_q: [0.4967, 0.5953, 0.1928, 0.0, 0.3, 0.3]
  right_grasper_q: [-0.4967, 0.5952, 0.1928, 0.0, 0.0, 0.0]
  render_rate_hz: 10.0
  grasper_kp: [20.0, 20.0, 400.0, 1.0, 0.5, 0.5]     # joint PD gains (N m/rad; insertion N/m)
  grasper_kd: [0.5, 0.5, 8.0, 0.02, 0.005, 0.005]
  arm_ik_guess: [0.0, -0.6, 1.5, 0.0, 0.6, 0.0]      # the arm's IK starts here (rad)

surgeon:                      # the simulated surgeon doing the LASTT exercise (ours)
  enabled: true
  seed: 0
  pins: 12
  speed_m_s: 0.03             # usual tip speed
  fast_speed_m_s: 0.12        # the fast moves that leave the view
  fast_move_probability: 0.15 # per pin
  pause_s: 0.4
  dominant: right             # the paper's users: right-handed

hardware:                     # the hardware station's link (stations.link has the messages)
  lcm_url: "memq://"          # a driver in another process here: udpm://239.255.76.67:7667?ttl=0
  status_channel: VIRTUOSE_STATUS
  command_channel: VIRTUOSE_COMMAND
  image_channel: ENDOSCOPE_IMAGES
  status_period_s: 0.002      # driver -> station
  command_period_s: 0.002     # station -> driver
  status_timeout_s: 0.05      # older status: hold still
  comanipulation_after_s: 0.5 # older still: the comanipulation fallback
  driver_command_timeout_s: 0.1   # the driver's own watchdog
  camera: lcm                 # lcm | device:N (framegrabber) | a video file
  camera_layout: interleaved  # of captured frames: left on even rows (Epiphan DVI2PCIe)
  calibration_file: ""        # stereo calibration JSON (endo-drake calibrate); "" = rectified
  image_jpeg_quality: 0       # > 0: JPEG images on the LCM camera channel
  min_insertion_m: 0.02       # workspace of the commanded tip
  max_insertion_m: 0.2
  max_tilt_deg: 60.0
  max_stiffness_n_per_mm: 2.0
