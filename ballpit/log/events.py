"""The vocabulary of `/events`: what the stages and the runner report, by kind.

Kinematics reports what its plan could not do; the runner watches the simulation and reports
what happened to the container and the balls. The failure-mode classifier
(`ballpit.analysis.failures`) reads these kinds, so they are spelled here once.
"""

# planned (kinematics stage)
IK_NOT_CONVERGED = "ik_not_converged"
JOINT_LIMIT = "joint_limit"
SINGULARITY = "singularity"
POUR_VARIANT = "pour_variant"
EXIT_AIM = "exit_aim"  # the pivot moved along the pour axis to put the exit point over the pit
PINCH_TURN = "pinch_turn"  # the pour planned for the container turned by the closing fingers (turn_deg, shift_m)
POUR_RAISED = "pour_raised"  # the pour planned higher to keep the arm clear of the pit and floor (raise_m, lowest_m)
TRANSPORT_LEVELLED = "transport_levelled"  # the move to the pit planned along a level path: the joint move tilted the hand (joint_tilt_deg, tilt_deg)
HELD_MEASURED = "held_measured"  # the pour re-planned for the held container as the second look measured it (turn_deg, shift_m)
PLANNED = frozenset({IK_NOT_CONVERGED, JOINT_LIMIT, SINGULARITY, POUR_VARIANT, EXIT_AIM, PINCH_TURN, POUR_RAISED,
                     TRANSPORT_LEVELLED})

# perception
PERCEPTION_WARNING = "perception_warning"  # e.g. a camera saw no valid depth

# observed in the simulation (runner)
CONTACT_BEFORE_GRASP = "contact_before_grasp"  # robot touched the container before closing
CONTAINER_DISPLACED = "container_displaced"  # the container moved before the grasp closed
CONTAINER_LIFTED = "container_lifted"  # the lift raised the container with the hand
GRASP_MISSED = "grasp_missed"  # the lift ended with the container still on the floor
GRASP_LOST = "grasp_lost"  # the container left the hand after the lift
BALL_LEFT_CONTAINER = "ball_left_container"  # a ball left the container (state tells when; x, y, z and outside_pit_m where)
BALL_IN_PIT = "ball_in_pit"
BALL_LEFT_PIT = "ball_left_pit"  # a ball that had landed in the ball pit bounced or rolled off its footprint (ball_in_pit again if it comes back)
SECOND_LOOK = "second_look"  # what the second look did: the pour re-planned and used, or why not (info or warning)
HELD_TURN = "held_turn"  # how far the container had turned in the hand between the closing and the pour (info; turn_deg about the approach axis)
POUR_TILT = "pour_tilt"  # how far the container tipped in the pour (info; short of the plan: it turned in the hand)
TRACKING_ERROR = "tracking_error"  # measured joints far from the commanded ones
ROBOT_STRUCK = "robot_struck"  # a robot link pressed on the floor or the ball pit (link, what, force_n)
SETTLED = "settled"  # the plan had ended and everything was at rest: the episode stopped there
POURED = "poured"  # the container level again after the pour and every ball still: nothing left to decide
LANDED = "landed"  # once the pour had begun, every ball in the ball pit and still: the outcome is decided
SCENE_INVALID = "scene_invalid"  # the scene could not be made or settled into a pouring task
CRASH = "crash"  # the episode raised outside any stage (a bug): the traceback is the message
