"""The Rerun view of episode logs (`ballpit replay view`): one recording, one blueprint.

    result = build_view([Path("ep.mcap")], Path("ep.rrd"))                  # save
    result = build_view([a, b], Path("cmp.rrd"), layout="side_by_side")      # an episode and its re-run
    result = build_view(failures, None, mode="serve")                        # web viewer on 127.0.0.1, free ports
    with result.viewer as viewer: viewer.wait()                              # leaving it stops the server

Each episode goes under its own entity prefix `/<label>` (the episode id, made unique), so any
number of logs share one recording. Under a prefix:

    world/robot/<link>                 Mesh3D (static) + Transform3D per joint sample (by FK)
    world/objects/<child>              Transform3D per /sim/objects message ("object", "ball/0"...)
    world/objects/object/mesh          Asset3D of the attached object mesh; balls get an Ellipsoids3D
    world/ball_pit                     Boxes3D from the resolved config
    world/contacts                     Points3D at every look of the recorder (labelled bodies and force;
                                       empty where nothing touched, so a contact shows while it holds)
    world/events                       Points3D labelled with each event, for `scene.EVENT_HOLD_S` from it
    world/cameras/<cam>                Transform3D (world_from_camera) + Pinhole, per capture
    world/cameras/<cam>/rgb|depth      Image, DepthImage
    world/cameras/<cam>/mask|gt_mask   SegmentationImage (predicted, ground truth) + AnnotationContext
    world/cameras/<cam>/detections     Boxes2D labelled with label and score (they hold with the capture
                                       they were found in: its image is shown with them)
    world/perception/cloud             Points3D, the merged cloud (per camera: camera_clouds/<cam>)
    world/grasp/candidates             LineStrips3D, a gripper outline per candidate, coloured by energy,
                                       labelled with it and "infeasible" where the gripper check failed
    world/grasp/ground_truth           LineStrips3D of the ground-truth grasps
    world/grasp/pose[/gripper]         Transform3D of the chosen grasp and its gripper outline
    world/grasp/pose/query_frame/points  Points3D, the query points at the chosen grasp
    plots/joints/<joint>/<kind>        Scalars: commanded, measured, planned
    plots/kinematics/<name>, plots/perception/quality, plots/events/<kind>/<value>,
    plots/contacts/max_normal_force    Scalars
    plots/grasp_energy/<candidate>     Scalars on the `step` timeline (optimiser iteration)
    log/planner|events|stages|outcome  TextLog
    log/verdict                        TextLog: what went wrong (the failure, warnings, errors, the planner around it)
    failure                            TextLog: the failure's marked points on the timeline (cause, when it showed)
    world/verdict/..., world/objects/object/verdict/...   the evidence of the verdict (`verdict.EVIDENCE`)
    outcome                            TextDocument (markdown): the verdict with its evidence and numbers,
                                       outcome, stages

The verdict is `ballpit.analysis.failures.classify`'s, as in the report and the table: the view,
the report and the table tell the same story.

Timelines: `sim_time` (a duration: every message's sim time, to the nanosecond the log keeps) and
`step` (optimiser iterations).
Bulk data (joint samples, link transforms, object poses, energies) goes through
`send_columns`, one call per entity; sparse data (captures, stage outputs) through `log`.
Topics absent from a log (a stage that failed, an episode cut short) leave their entities out.

The package: `recording` builds the recording (`build_view`), `blueprint` lays it out and names
every entity path (`EpisodeEntities`: the loggers and the layout take their paths from it), the
entity loggers are `robot` (with `robot_meshes`), `scene`, `plots` and `text`, `columns` holds
the timelines they share, `verdict` the failure's verdict and evidence, and `server` runs the web
viewer.
"""

from ballpit.replay.view.recording import ViewResult, build_view

__all__ = ["ViewResult", "build_view"]
