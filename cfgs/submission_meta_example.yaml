# META file for tools/make_submission.py (and tools/test.py --submission): the MotionChallengeSubmission
# fields the Waymo server requires. Copy it, fill in your own values.
account_name: you@example.com            # the e-mail address registered with waymo.com/open
unique_method_name: MTR-F3-EKF           # shown on the leaderboard; unique per account
authors: [First Author, Second Author]   # at least one
affiliation: Your Lab
description: MTR with a stochastic kinematic (F3, EKF variance) motion decoder head
method_link: https://github.com/your/mtr_kinematic
uses_lidar_data: false
uses_camera_data: false
uses_public_model_pretraining: false
public_model_names: []                   # required non-empty when uses_public_model_pretraining is true
# num_model_parameters: "2.1M"           # a string (or an int, formatted); counted from --ckpt when absent
