"""The benchmarks' scene sets: the load test's layouts and their perturbed copies."""

from __future__ import annotations

from bench.scenes import loadtest_scenes


def test_loadtest_scenes_give_both_layouts_and_a_perturbed_copy_of_the_hazard() -> None:
    cases = loadtest_scenes(4)
    assert list(cases) == ["load test hazard layout", "load test clear layout",
                           "load test hazard layout, perturbed"]
    assert [len(scenes) for scenes in cases.values()] == [4, 4, 4]
    hazard = cases["load test hazard layout"]
    perturbed = cases["load test hazard layout, perturbed"]
    for original, moved in zip(hazard, perturbed, strict=True):
        assert [a.id for a in moved.agents] == [a.id for a in original.agents]
        assert all(a.x != b.x and a.heading != b.heading
                   for a, b in zip(original.agents, moved.agents, strict=True))
    assert any(a.yaw_rate != 0.0 for scene in perturbed for a in scene.agents)
    assert loadtest_scenes(4)["load test hazard layout, perturbed"] == perturbed  # seeded
