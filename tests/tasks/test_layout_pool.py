"""Room-coverage layouts the ManiSkill way: a pool drawn per sub-scene at reconfiguration (real CPU sim)."""

from __future__ import annotations

import logging

import gymnasium as gym
import numpy as np
import pytest
import torch

import cvm_bench.tasks.room_coverage  # noqa: F401  (registers the ids)
from cvm_bench.coverage import FloorPlan

TASK = "CVM-RoomCoverage-Easy-v1"
POOL = [3, 11, 42, 77]


def _make(**kw):
    return gym.make(TASK, num_envs=1, sim_backend="cpu", obs_mode="state", max_episode_steps=20, **kw)


def _plan_key(env) -> str:
    return repr(env.unwrapped.plans[0].to_dict())


def test_ordinary_resets_keep_the_scene():
    env = _make(layout_pool=POOL, reconfiguration_freq=0)
    try:
        u = env.unwrapped
        builds, plan, scene = u.num_scene_builds, _plan_key(env), u.scene
        walls = u.scene.actors["walls_0"]
        starts = []
        for seed in (5, None, 9, 5):
            _, info = env.reset(seed=seed)
            assert info["reconfigure"] is False
            starts.append(u._start.clone())
            env.step(np.array([1]))
        assert u.num_scene_builds == builds and _plan_key(env) == plan  # never rebuilt
        assert u.scene is scene and u.scene.actors["walls_0"] is walls
        assert torch.equal(starts[0], starts[3]) and not torch.equal(starts[0], starts[2])  # episodes still vary
        _, info = env.reset(seed=5, options=dict(reconfigure=True))
        assert info["reconfigure"] is True and u.num_scene_builds == builds + 1
    finally:
        env.close()


def test_reconfiguration_draws_from_the_pool_deterministically():
    pool_keys = {repr(FloorPlan.generate("1F6R-easy", s).to_dict()): s for s in POOL}
    env = _make(layout_pool=POOL, reconfiguration_freq=0)
    try:
        drawn = {}
        for seed in range(12):
            env.reset(seed=seed, options=dict(reconfigure=True))
            drawn[seed] = _plan_key(env)
            assert drawn[seed] in pool_keys  # only pool layouts
        for seed in (0, 7, 3):  # the same seed draws the same layout, whatever came before
            env.reset(seed=seed, options=dict(reconfigure=True))
            assert _plan_key(env) == drawn[seed]
        assert len(set(drawn.values())) >= 3  # the draw does depend on the seed
    finally:
        env.close()
    env = _make(layout_pool=POOL, reconfiguration_freq=0)  # a second env: the same draws
    try:
        for seed in (0, 7):
            env.reset(seed=seed, options=dict(reconfigure=True))
            assert _plan_key(env) == drawn[seed]
    finally:
        env.close()


def test_reconfiguration_freq_and_its_defaults():
    env = _make(layout_pool=POOL, reconfiguration_freq=2)
    try:
        u = env.unwrapped
        b0 = u.num_scene_builds
        flags = [env.reset(seed=s)[1]["reconfigure"] for s in range(1, 5)]
        assert u.num_scene_builds - b0 == sum(flags) == 2 and flags == [False, True, False, True]
    finally:
        env.close()
    # ManiSkill's object-set default: one env with a varied pool redraws at every reset; fixed layouts never
    for kw, freq in ((dict(layout_pool=POOL), 1), (dict(layout_pool=[3]), 0), (dict(layout_seed=3), 0), ({}, 1)):
        env = _make(**kw)
        try:
            assert env.unwrapped.reconfiguration_freq == freq, kw
        finally:
            env.close()
    env = _make(layout_seed=3)  # one fixed layout: resets with any seed keep it and the scene
    try:
        u = env.unwrapped
        builds = u.num_scene_builds
        for seed in (0, 1, 2):
            env.reset(seed=seed)
        assert u.num_scene_builds == builds
        assert u.plans[0].to_dict() == FloorPlan.generate("1F6R-easy", 3).to_dict()
    finally:
        env.close()


def test_pool_of_plans_and_bad_pools():
    room, hall = FloorPlan.single_room(4.0, 4.0), FloorPlan.from_rectangles([(0, 0, 4, 4), (4, 0, 8, 3)])
    env = _make(layout_pool=[room, hall.to_dict()], reconfiguration_freq=0)
    try:
        seen = set()
        for seed in range(6):
            env.reset(seed=seed, options=dict(reconfigure=True))
            seen.add(env.unwrapped.plans[0].num_rooms)
        assert seen == {1, 2}
    finally:
        env.close()
    for bad, match in (([], "non-empty"), ("0", "non-empty"), ([1, -2], r"layout_pool\[1\]"),
                       ([1, 2.5], "floor_plan must be"), ([True], r"layout_pool\[0\]")):
        with pytest.raises(ValueError, match=match):
            _make(layout_pool=bad)
    with pytest.raises(ValueError, match="at most one of"):
        _make(layout_pool=POOL, layout_seed=1)


def test_no_initial_pose_warnings(caplog):
    with caplog.at_level(logging.WARNING):
        env = _make(layout_pool=POOL)  # one env: every reset reconfigures
        try:
            for seed in range(3):
                env.reset(seed=seed)
        finally:
            env.close()
        hard = gym.make("CVM-RoomCoverage-Hard-v1", num_envs=1, sim_backend="cpu", layout_seed=3)  # with a ramp
        hard.close()
    text = caplog.text
    assert "No initial pose" not in text, text
