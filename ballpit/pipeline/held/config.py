"""Config of the second look (`ballpit.pipeline.held.stage`): off by default."""

from pydantic import Field, field_validator

from ballpit.configbase import Section


class HeldConfig(Section):
    """Whether to look again once the container is lifted, and how its points are found and
    registered against the first look's cloud."""

    # On: at the end of the lift the cameras capture again, the held container's motion since
    # the first look is measured (the `held` stage) and the pour is planned again for it (the
    # `repour` stage), used from there on when it agrees with what was executed.
    enabled: bool = False
    min_height: float = Field(0.02, ge=0.0, le=1.0)  # m above the floor: the floor is not the container
    reach: float = Field(0.45, gt=0.0, le=2.0)  # m from the hand: no container point lies farther
    self_margin: float = Field(0.015, ge=0.0, le=0.1)  # m from the robot's own surface (its links at the measured joints)
    voxel: float = Field(0.004, ge=0.0, le=0.05)  # m: the second look's points thinned to one per voxel (0: all)
    # m: the first look's cloud, registered onto them, thinned so (0: all). Measured on a 30 cm
    # basket (62 880 points): 8 mm kept 6 894 and halved the stage's time; the turn found moved 0.1 deg.
    source_voxel: float = Field(0.008, ge=0.0, le=0.05)
    # ICP (point-to-plane), coarse to fine: each its largest correspondence distance (m).
    icp_distances: tuple[float, ...] = (0.03, 0.015, 0.008)
    normal_radius: float = Field(0.02, gt=0.0, le=0.2)  # m: the normals of the second look's points
    min_points: int = Field(50, ge=3, le=1_000_000)  # fewer second-look points: no measurement
    # The share of the first cloud's points within the last distance of a second-look point:
    # below it the registration is not trusted (session 30's study, with open3d's ICP: 0.9 and
    # more where it found the turn, 0.31 and 0.49 for the two of 100 it did not; session 31, real-
    # size baskets at 2077: 95 of 100 trusted, fitness 0.00-0.70 in the other 5).
    min_fitness: float = Field(0.8, ge=0.0, le=1.0)

    @field_validator("icp_distances")
    @classmethod
    def _decreasing(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if not value or any(d <= 0 for d in value) or list(value) != sorted(value, reverse=True):
            raise ValueError("must be one or more positive distances, largest first")
        return value
