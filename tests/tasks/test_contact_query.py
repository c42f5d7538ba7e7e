"""The bimanual tasks' grasp flags: one contact-pair query for all (finger, actor, sub-scene) pairs.

``BimanualPepperEnv._grasp_flags`` decides with ``grasp_from_forces`` (ManiSkill's ``Panda.is_grasping``
criterion, batched) on both backends. On the GPU sim the forces come from one
``px.gpu_create_contact_pair_impulse_query`` over ``contact_pairs``' list, built once per scene and keyed
by the structs that own the bodies (both Pandas' finger links share their names, which made ManiSkill's
name-keyed query cache rebuild on every call). CPU tests: the pair list of real envs, the criterion
against hand-made forces, and the GPU path's bookkeeping (pair order, the reshape, one build, subsets)
against a stand-in PhysX system; the gpu test runs the real query on physx_cuda.
"""

from __future__ import annotations

from types import SimpleNamespace

import gymnasium as gym
import pytest
import torch

import cvm_bench  # noqa: F401  (registers the task ids)
from cvm_bench.tasks.bimanual import BimanualPepperEnv, contact_pairs, grasp_from_forces

CAM = 32


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("CVM_BENCH_CACHE", str(tmp_path_factory.getbasetemp() / "cvm_cache"))


# ------------------------------------------------------------------ (a) the pair list of real envs
@pytest.mark.parametrize("task", ["CVM-Handover-v1", "CVM-TargetedHandover-v1"])
def test_pair_list_has_one_pair_per_finger_and_actor(task):
    env = gym.make(task, obs_mode="state", camera_size=CAM)
    env.reset(seed=0)
    base = env.unwrapped
    actors = base._contact_actors()
    assert len(actors) == 1 + len(base.distractors)
    if task == "CVM-TargetedHandover-v1":
        assert len(actors) == 1 + base.MAX_DISTRACTORS
    pairs = base._contact_pairs()
    assert len(pairs) == 4 * len(actors) * base.num_envs
    keys = [(f.entity.global_id, a.entity.global_id) for f, a in pairs]
    assert len(set(keys)) == len(keys)  # no (finger, actor) pair twice
    fingers = base._grasp_fingers()
    finger_ids = [link._bodies[0].entity.global_id for link in fingers]
    assert len(set(finger_ids)) == 4  # left and right fingers are distinct bodies ...
    assert fingers[0].name == fingers[2].name and fingers[1].name == fingers[3].name  # ... named alike
    # ordered [finger][actor] (N = 1): row f * A + a pairs finger f with actor a
    for k, (f, a) in enumerate(pairs):
        assert f is fingers[k // len(actors)]._bodies[0] and a is actors[k % len(actors)]._bodies[0]
    assert base._grasp_queries == {} and base._grasp_query_builds == 0  # the CPU sim builds no query
    env.reset(seed=1, options=dict(reconfigure=True))  # a new scene: new bodies, an emptied cache
    assert base._grasp_queries == {}
    new_keys = {(f.entity, a.entity) for f, a in base._contact_pairs()}
    assert not new_keys & {(f.entity, a.entity) for f, a in pairs}
    env.close()


# ------------------------------------------------------------------ (b) the criterion, hand-made forces
def _dirs(n: int) -> torch.Tensor:
    """(4, N, 3) opening directions: finger 1 of each hand opens along +y, finger 2 along -y."""
    d = torch.tensor([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]] * 2)
    return d[:, None, :].expand(4, n, 3).clone()


def test_grasp_from_forces_hand_made():
    n, a = 3, 2
    f = torch.zeros((4, n, a, 3))
    y = torch.tensor([0.0, 1.0, 0.0])
    # env 0: the left hand squeezes object 0 (each finger pushed open by 2 N); the right hand squeezes object 1
    # with the forces 80 deg off (still within 85 deg)
    f[0, 0, 0], f[1, 0, 0] = 2 * y, -2 * y
    tilt = torch.tensor([0.0, float(torch.cos(torch.deg2rad(torch.tensor(80.0)))), 0.0])
    tilt[2] = float(torch.sin(torch.deg2rad(torch.tensor(80.0))))
    f[2, 0, 1], f[3, 0, 1] = tilt, torch.tensor([0.0, -tilt[1], tilt[2]])
    # env 1: one finger only (left finger 1 on object 0); the right hand's fingers at 0.4 N (< 0.5 N) on object 1
    f[0, 1, 0] = 2 * y
    f[2, 1, 1], f[3, 1, 1] = 0.4 * y, -0.4 * y
    # env 2: left squeeze of object 0 at 86 deg (> 85 deg); right fingers pulled (force against the direction)
    t86 = torch.deg2rad(torch.tensor(86.0))
    f[0, 2, 0] = 3 * torch.stack([torch.zeros(()), torch.cos(t86), torch.sin(t86)])
    f[1, 2, 0] = 3 * torch.stack([torch.zeros(()), -torch.cos(t86), torch.sin(t86)])
    f[2, 2, 0], f[3, 2, 0] = -2 * y, 2 * y
    got = grasp_from_forces(f, _dirs(n))
    assert got.shape == (2, n, a) and got.dtype == torch.bool
    want = torch.zeros((2, n, a), dtype=torch.bool)
    want[0, 0, 0] = want[1, 0, 1] = True
    assert torch.equal(got, want)
    # the env's thresholds are ManiSkill's defaults (is_grasping(min_force=0.5, max_angle=85))
    assert (BimanualPepperEnv.GRASP_MIN_FORCE, BimanualPepperEnv.GRASP_MAX_ANGLE_DEG) == (0.5, 85.0)
    # the bounds are inclusive, as is_grasping's (>= min_force, <= max_angle)
    edge = torch.zeros((4, 1, 1, 3))
    edge[0, 0, 0], edge[1, 0, 0] = 0.5 * y, -0.5 * y
    assert grasp_from_forces(edge, _dirs(1))[0, 0, 0]
    assert not grasp_from_forces(edge, _dirs(1), min_force=0.6)[0, 0, 0]
    with pytest.raises(ValueError, match="forces"):
        grasp_from_forces(torch.zeros((2, n, a, 3)), _dirs(n))
    with pytest.raises(ValueError, match="finger_dirs"):
        grasp_from_forces(f, _dirs(n + 1))


# ------------------------------------------------------------------ the GPU path against a stand-in PhysX
class _Body:
    def __init__(self, owner: str, scene: int):
        self.owner, self.scene = owner, scene

    def __repr__(self):
        return f"{self.owner}@{self.scene}"


def _struct(name: str, scene_order: list[int], opening: float = 1.0):
    """A Link/Actor stand-in: one body per sub-scene, listed in ``scene_order``; the pose of an identity frame
    (a finger's opening direction is then +-y)."""
    n = len(scene_order)
    return SimpleNamespace(
        name=name,
        _bodies=[_Body(name, s) for s in scene_order],
        _scene_idxs=torch.tensor(scene_order, dtype=torch.int32),
        pose=SimpleNamespace(to_transformation_matrix=lambda: torch.eye(4).expand(n, 4, 4)),
    )


class _Px:
    """gpu_create_contact_pair_impulse_query / gpu_query_contact_pair_impulses over a table of forces."""

    timestep = 0.01

    def __init__(self):
        self.forces: dict = {}  # (finger name, actor name, sub-scene) -> force (3,) on the finger
        self.created: list = []

    def gpu_create_contact_pair_impulse_query(self, pairs):
        query = SimpleNamespace(pairs=list(pairs), cuda_impulses=None)
        self.created.append(query)
        return query

    def gpu_query_contact_pair_impulses(self, query):
        rows = []
        for f, a in query.pairs:
            assert f.scene == a.scene  # a pair's two bodies share a sub-scene
            rows.append(self.forces.get((f.owner, a.owner, f.scene), torch.zeros(3)) * self.timestep)
        impulses = torch.stack(rows)
        query.cuda_impulses = SimpleNamespace(torch=lambda: impulses)


class _FakeEnv:
    """The GPU branch of BimanualPepperEnv._grasp_flags, run on stand-ins."""

    GRASP_MIN_FORCE = BimanualPepperEnv.GRASP_MIN_FORCE
    GRASP_MAX_ANGLE_DEG = BimanualPepperEnv.GRASP_MAX_ANGLE_DEG
    gpu_sim_enabled = True
    _grasp_fingers = BimanualPepperEnv._grasp_fingers
    _grasp_from_forces = BimanualPepperEnv._grasp_from_forces
    _contact_pairs = BimanualPepperEnv._contact_pairs
    _contact_actors = BimanualPepperEnv._contact_actors
    _grasp_query = BimanualPepperEnv._grasp_query
    _gpu_grasp_forces = BimanualPepperEnv._gpu_grasp_forces
    _grasp_flags = BimanualPepperEnv._grasp_flags

    def __init__(self, n: int):
        self.num_envs = n
        order = list(range(n))
        self.left_agent = SimpleNamespace(finger1_link=_struct("panda_leftfinger", order),
                                          finger2_link=_struct("panda_rightfinger", order))
        self.right_agent = SimpleNamespace(finger1_link=_struct("panda_leftfinger", order),
                                           finger2_link=_struct("panda_rightfinger", order))
        self.pepper = _struct("pepper", order)
        # a merged actor whose bodies are not listed in sub-scene order: pairs go by _scene_idxs
        self.distractors = [_struct("distractor0", order[::-1]), _struct("distractor1", order[1:] + order[:1])]
        self.scene = SimpleNamespace(px=_Px())
        self._grasp_queries, self._grasp_query_builds = {}, 0


def test_gpu_path_bookkeeping_on_a_stand_in():
    n = 3
    env = _FakeEnv(n)
    px = env.scene.px
    fingers = env._grasp_fingers()
    names = ["L1", "L2", "R1", "R2"]
    for f, nm in zip(fingers, names):  # unique names for the table below (the real ones are shared)
        for b in f._bodies:
            b.owner = nm
    y = torch.tensor([0.0, 1.0, 0.0])

    def squeeze(hand: str, actor: str, scene: int, force: float = 2.0):
        px.forces[(hand + "1", actor, scene)] = force * y
        px.forces[(hand + "2", actor, scene)] = -force * y

    squeeze("L", "pepper", 0)
    squeeze("R", "distractor0", 0)
    squeeze("R", "pepper", 1)
    px.forces[("L1", "distractor1", 1)] = 2 * y  # one finger only
    squeeze("L", "distractor1", 2)
    squeeze("R", "distractor1", 2, force=0.3)  # too weak
    actors = env._contact_actors()
    # the pair list, [finger][sub-scene][actor], and the forces it reshapes to
    pairs = env._contact_pairs()
    assert len(pairs) == 4 * n * 3
    for k, (f, a) in enumerate(pairs):
        fi, rest = divmod(k, n * 3)
        si, ai = divmod(rest, 3)
        assert f.owner == names[fi] and a.owner == actors[ai].name and f.scene == a.scene == si
    forces = env._gpu_grasp_forces(actors)
    assert forces.shape == (4, n, 3, 3)
    assert torch.allclose(forces[0, 0, 0], 2 * y) and torch.allclose(forces[3, 1, 0], -2 * y)
    assert torch.allclose(forces[0, 1, 2], 2 * y) and torch.allclose(forces[1, 1, 2], torch.zeros(3))

    want = torch.zeros((2, n, 3), dtype=torch.bool)
    want[0, 0, 0] = want[1, 0, 1] = want[1, 1, 0] = want[0, 2, 2] = True
    for _ in range(5):
        assert torch.equal(env._grasp_flags(actors), want)
    # subsets and reorderings of [pepper, distractors] read the same query's columns
    assert torch.equal(env._grasp_flags([env.pepper]), want[:, :, :1])
    assert torch.equal(env._grasp_flags([env.distractors[1], env.pepper]), want[:, :, [2, 0]])
    assert env._grasp_query_builds == 1 and len(px.created) == 1
    # an actor outside them: a query of its own, built once
    other = _struct("other", list(range(n)))
    px.forces[("L1", "other", 1)], px.forces[("L2", "other", 1)] = y, -y
    for _ in range(3):
        got = env._grasp_flags([other])
    assert got[:, :, 0].tolist() == [[False, True, False], [False, False, False]]
    assert env._grasp_query_builds == 2 and len(px.created) == 2
    # a struct without a body in every sub-scene is refused by name
    with pytest.raises(ValueError, match="'partial'"):
        contact_pairs(fingers, [_struct("partial", [0, 1])], n)


# ------------------------------------------------------------------ (c) the real query on physx_cuda
@pytest.mark.gpu
def test_gpu_query_built_once_and_equal_to_is_grasping():
    """num_envs=4 on physx_cuda: the grasp query is built once (at the reconfiguration) over reset + 10 steps,
    and the flags equal ``agent.is_grasping`` per agent and object. Grasps come from the CPU solver: the
    states of a TargetedHandover episode where the left hand holds the pepper, both hold it and none does,
    set in the GPU sub-scenes (reset with the same seed, so the same objects), then the solver's action held."""
    from cvm_bench.tasks.solutions import get_solver

    task = "CVM-TargetedHandover-v1"
    solve, kw = get_solver(task)
    cpu = gym.make(task, obs_mode="state", **kw)
    record = []
    step = cpu.step

    def recording_step(action):
        out = step(action)
        b = cpu.unwrapped
        record.append((action, b.get_state_dict(), tuple(b._grasp_flags([b.pepper])[:, 0, 0].tolist())))
        return out

    cpu.step = recording_step
    assert solve(cpu, 0)["success"]
    cpu.close()
    picks = []
    for pattern in [(True, False), (True, True), (False, False), (True, False)]:
        idxs = [i for i, (*_, p) in enumerate(record) if p == pattern]
        assert idxs, pattern
        picks.append(idxs[min(len(idxs) // 2 + len(picks), len(idxs) - 1)])

    env = gym.make(task, num_envs=4, sim_backend="physx_cuda", obs_mode="state", **kw)
    base = env.unwrapped
    env.reset(seed=[0] * 4)
    assert base._grasp_query_builds == 1
    dev = base.device

    def stack(leaves):
        if isinstance(leaves[0], dict):
            return {k: stack([leaf[k] for leaf in leaves]) for k in leaves[0]}
        return torch.cat([torch.as_tensor(leaf).reshape(1, -1) for leaf in leaves]).to(dev)

    base.set_state_dict(stack([record[i][1] for i in picks]))
    action = stack([record[i][0] for i in picks])
    actors = base._contact_actors()
    seen = torch.zeros((2, 4), dtype=torch.bool, device=dev)
    for _ in range(10):
        _, _, _, _, info = env.step(action)
        flags = base._grasp_flags(actors)
        reference = torch.stack(
            [torch.stack([agent.is_grasping(o) for o in actors], dim=1) for agent in (base.left_agent,
                                                                                      base.right_agent)]
        )
        assert torch.equal(flags, reference), (flags, reference)
        assert torch.equal(info["is_grasped_left"], flags[0, :, 0])
        assert torch.equal(info["is_grasped_right"], flags[1, :, 0])
        seen |= flags[:, :, 0]
    assert base._grasp_query_builds == 1
    # the held grasps held on the GPU too: [left, both, none, left]
    assert seen[0].tolist() == [True, True, False, True] and seen[1].tolist() == [False, True, False, False], seen
    env.reset()  # a reset without reconfiguration keeps the query
    env.step(action)
    assert base._grasp_query_builds == 1
    env.close()
