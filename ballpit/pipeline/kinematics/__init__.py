"""Kinematics stage: differential IK on the Panda and the pour state machine.

    from ballpit.pipeline.kinematics.stage import plan_episode
    plan = plan_episode(grasp_pose, initial_joints, ball_pit_position, config.kinematics,
                        container_position=container_centre)

`robot` is the kinematic model, `ik` the damped-least-squares solver, `planner` the state
machine's geometry, `stage` the pure function that turns them into an executable plan. Nothing is
imported here: `ballpit.config` imports this package's `config`, and must not pull in torch.
"""
