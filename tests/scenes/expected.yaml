# Expected outcome of scene -> path -> joints -> timing for each scene in this folder:
# "ok", or {outcome: <SloshplanError subclass name>, key: <SceneError key>, joint: <joint name>}.
# Scenes not listed here must run or fail with some SloshplanError (never a bare exception).
arc_comau.yaml: {outcome: ok, t_end_s: [1.0, 1.4]}     # thesis Path 1 on the Comau, joint speed bound
full_2pi_yaw.yaml: ok                                   # yaw 0 -> 2 pi (joint 6 has +-2700 deg)
free_tray.yaml: ok                                      # no robot: tray limits only
tiny_move.yaml: {outcome: ok, t_end_s: [0.005, 0.05]}   # 1 mm on the Comau
tiny_free_move.yaml: {outcome: ok, t_end_s: [0.0044, 0.0046]}  # 0.1 mm, a = 20: 2 sqrt(L / a)
long_free_move.yaml: ok                                 # 40 m, four turns, no robot
long_move.yaml: ok                                      # 2.4 m sweep across the Comau's workspace
trajectory2_duplicated_control_points.yaml: ok          # thesis Path 2: repeated control points
volumes.yaml: ok                                        # Path 2 way-volumes, rho = 50 mm
turn_in_place.yaml: {outcome: ok, t_end_s: [0.3, 0.5]}  # yaw only
near_singular.yaml: {outcome: UnreachableError}         # stretches the arm (elbow singularity)
unreachable.yaml: {outcome: UnreachableError}           # start 3 m from the base
joint_limit.yaml: {outcome: UnreachableError, joint: joint_1}
duplicated_points.yaml: {outcome: SceneError, key: "motion.points_m[2]"}
nothing_to_move.yaml: {outcome: SceneError, key: motion.control_points_m}
single_point.yaml: {outcome: SceneError, key: motion.points_m}
nan_value.yaml: {outcome: SceneError, key: "motion.control_points_m[0][2]"}
negative_radius.yaml: {outcome: SceneError, key: container.radius_m}
unknown_key.yaml: {outcome: SceneError, key: motion.control_point_m}
yaml_syntax.yaml: {outcome: SceneError}
missing_urdf.yaml: {outcome: InputFileError}
