"""Silent UAVs that fell silent together (agent/protocol/keepout.py, rule (d)): the far side of a
partition is alive and flies its mission on, so its last positions and known courses stay
covered while it is silent; a lone silent UAV keeps the contingency model. Pure, virtual time."""
from __future__ import annotations

from agent.protocol.heartbeat import Mode
from agent.protocol.keepout import (
    KeepOutParams,
    Silent,
    fell_silent_together,
    keepouts,
    layer_clear_s,
    layers_crossed,
    mission_course,
    occupied,
    standoff_goal,
)
from agent.protocol.mission import Target, TargetMode

P = KeepOutParams(heartbeat_period_s=1.0, lost_after_s=4.0, control_period_s=0.2, mission_altitude_m=60.0,
                  safe_altitude_m=75.0, climb_rate_mps=2.5, max_speed_mps=10.0, safety_radius_m=15.0,
                  margin_m=3.0, layer_separation_m=10.0)
LATE = layer_clear_s(60.0, 60.0, P) + 1000.0  # long after every contingency of a lone UAV has left the layer


def silent(uav: int, x: float, y: float, silent_s: float, **kw: object) -> Silent:
    base: dict = dict(uav=uav, x=x, y=y, z=60.0, vx=0.0, vy=0.0, silent_s=silent_s, heard_us=int((5000.0 - silent_s) * 1e6),
                      cut_off=False, homebound=False, home=(0.0, -300.0), rank=uav)
    base.update(kw)
    return Silent(**base)


def test_holders_that_fell_silent_together_keep_their_points_while_silent() -> None:
    a, b = silent(1, 100.0, 0.0, LATE), silent(2, 400.0, 0.0, LATE + 0.7)
    ks = keepouts([a, b], P)
    assert occupied(100.0, 0.0, 60.0, ks, P) and occupied(400.0, 0.0, 60.0, ks, P)


def test_a_lone_silent_holder_keeps_the_contingency_model() -> None:
    ks = keepouts([silent(1, 100.0, 0.0, LATE)], P)
    assert not occupied(100.0, 0.0, 60.0, ks, P)  # landed by the failsafe, or holding on the safe layer
    assert occupied(100.0, 0.0, 75.0, ks, P)
    far_apart = keepouts([silent(1, 100.0, 0.0, LATE), silent(2, 400.0, 0.0, LATE + 3 * P.together_s)], P)
    assert not occupied(100.0, 0.0, 60.0, far_apart, P)


def test_together_means_stamped_within_2T_plus_c_and_never_a_cut_off_uav() -> None:
    assert P.together_s == 2 * 1.0 + 0.2
    # rows relayed to us at one instant (equal silent times) with stamps 50 s apart: not together
    relayed = [silent(1, 0, 0, 9.0, heard_us=100_000_000), silent(2, 0, 0, 9.0, heard_us=150_000_000)]
    assert fell_silent_together(relayed, P) == set()
    assert fell_silent_together([silent(1, 0, 0, 9.0), silent(2, 0, 0, 11.2), silent(3, 0, 0, 20.0)], P) == {1, 2}
    assert fell_silent_together([silent(1, 0, 0, 9.0), silent(2, 0, 0, 9.5, cut_off=True)], P) == set()


def test_a_partitioned_uav_in_transit_covers_its_way_to_its_target_and_the_target() -> None:
    course = ((500.0, 0.0),)
    a = silent(1, 100.0, 0.0, LATE, vx=8.0, course=course)
    ks = keepouts([a, silent(2, -400.0, 0.0, LATE)], P)
    for x in (100.0, 300.0, 500.0):
        assert occupied(x, 0.0, 60.0, ks, P), x
    assert not occupied(300.0, 120.0, 60.0, ks, P)
    assert not occupied(300.0, 0.0, 90.0, ks, P)  # its layer only


def test_after_the_end_a_partitioned_uav_is_covered_on_its_way_home() -> None:
    ks = keepouts([silent(1, 100.0, 0.0, LATE), silent(2, -400.0, 0.0, LATE)], P, ended=True)
    assert occupied(50.0, -150.0, 60.0, ks, P)  # halfway from (100, 0) to its home (0, -300)
    assert occupied(0.0, -300.0, 10.0, ks, P)  # and its landing there


def test_the_course_is_the_target_or_the_want() -> None:
    hover = Target(0, 1, TargetMode.HOVER, ((10.0, 20.0),), (10.0, 20.0), "T0")
    patrol = Target(1, 3, TargetMode.PATROL, ((0.0, 0.0), (50.0, 0.0)), (0.0, 0.0), "T1")
    targets = {0: hover, 1: patrol}
    assert mission_course(int(Mode.ON_TARGET), 0, None, targets) == ((10.0, 20.0),)
    assert mission_course(int(Mode.TRANSIT), 1, None, targets) == ((0.0, 0.0), (50.0, 0.0), (0.0, 0.0))
    assert mission_course(int(Mode.CONTENDING), 1, 0, targets) == ((10.0, 20.0),)
    assert mission_course(int(Mode.UNASSIGNED), None, None, targets) == ()
    assert mission_course(int(Mode.ON_TARGET), 0xFFFF, None, targets) == ()


def test_a_climb_from_below_the_mission_layer_to_the_safe_layer_crosses_the_mission_layer() -> None:
    assert layers_crossed(5.0, 75.0, P) == [60.0]  # after a partial failsafe landing: enter 60 m only where clear
    assert layers_crossed(60.0, 75.0, P) == []  # a cut-off climb starts in the mission layer
    assert layers_crossed(75.0, 60.0, P) == []
    assert layers_crossed(0.0, 60.0, P) == []
    assert layers_crossed(90.0, 5.0, P) == [60.0, 75.0]


def test_a_standoff_goal_is_never_left_inside_a_capsule() -> None:
    """Approaching a partitioned UAV's target from beside its course: the discs of the capsule
    push the goal from one into the next; the goal is the first clear point on the way back."""
    a = silent(1, 100.0, 0.0, LATE, vx=8.0, course=((100.0, 400.0),))
    ks = keepouts([a, silent(2, -900.0, 0.0, LATE)], P)
    for here in ((200.0, 400.0), (160.0, 390.0), (100.0, 700.0)):
        g = standoff_goal(100.0, 400.0, 60.0, here, ks, P)
        assert not occupied(*g, 60.0, ks, P), (here, g)
