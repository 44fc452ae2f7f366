"""Kinematics stage: differential IK on the Panda and the pour state machine.

    from ballpit.pipeline.kinematics.stage import plan_episode
    plan = plan_episode(grasp_pose, cloud, initial_joints, ball_pit_position, config.kinematics, arm=arm)

`ik` is the damped-least-squares solver (on `ballpit.pipeline.robot`), `planner` the state
machine's geometry, `pour_point` where the pour pivots (from the container's cloud), `stage` the
pure function that turns them into an executable plan. Nothing is imported here:
`ballpit.config` imports this package's `config`, and must not pull in torch.
"""
