"""Rendering with pygame-ce (headless): frames, change between steps, far-away agents, overlays."""

import numpy as np
import pytest

from rebar_env import parallel_env


def _frame_env(name="rvo-pair-si", **kw):
    env = parallel_env(name, render_mode="rgb_array", render_size=160, **kw)
    env.reset(seed=0)
    return env


def test_rgb_array_frames_have_the_right_shape_and_change():
    env = _frame_env("vector-field-10")
    f0 = env.render()
    assert f0.shape == (160, 160, 3) and f0.dtype == np.uint8
    env.step({a: np.array([1.0, 0.5]) for a in env.agents})
    f1 = env.render()
    assert f1.shape == f0.shape and not np.array_equal(f0, f1)
    assert len(np.unique(f1.reshape(-1, 3), axis=0)) > 5  # more than a blank canvas
    env.close()


def test_collisions_are_drawn_differently():
    kw = dict(eps=0.0, collision=0.5)
    env = _frame_env(**kw)
    env.reset(options={"initial_state": [[3, 5, 0, 0], [7, 5, 0, 0]]})
    apart = env.render()
    env.reset(options={"initial_state": [[5, 5, 0, 0], [5.3, 5, 0, 0]]})
    together = env.render()
    red = np.array([220, 40, 40])
    assert not np.any(np.all(apart == red, axis=-1))
    assert np.any(np.all(together == red, axis=-1))


@pytest.mark.parametrize("far", [30.0, 1e6, 1e200])
def test_agents_far_outside_the_view_do_not_crash(far):
    env = _frame_env("circle-swap", n_agents=3, eps=0.0)
    env.reset(options={"initial_state": [[far, -far, far, 0], [-far, far, 0, far], [0, 0, 0, 0]]})
    frame = env.render()
    assert frame.shape == (160, 160, 3)
    for _ in range(3):
        env.step({a: np.ones(2) for a in env.agents})
        assert env.render().shape == (160, 160, 3)


def test_overlay_polygons_pairs_and_callables():
    env = _frame_env(eps=0.0)
    env.reset(options={"initial_state": [[2, 2, 0, 0], [8, 8, 0, 0]]})
    base = env.render()
    square = np.array([[4.0, 4.0], [6.0, 4.0], [6.0, 6.0], [4.0, 6.0]])
    env.renderer.set_overlay(polygons=[(square, (255, 0, 255, 255))], highlighted_pairs=[(0, 1)])
    with_overlay = env.render()
    # world (5.5, 4.5) -> pixel (87, 87): inside the square, off the highlighted pair's line
    assert with_overlay[87, 87].tolist() == [255, 0, 255]
    assert base[87, 87].tolist() != [255, 0, 255]
    seen = []
    env.renderer.overlays.append(lambda canvas: seen.append(canvas.state.copy()))
    env.renderer.overlays.append(lambda canvas: canvas.circle((1.0, 9.0), 0.5, (0, 255, 0)))
    frame = env.render()
    assert len(seen) == 1 and np.array_equal(seen[0], env.true_state)
    assert np.any(np.all(frame == [0, 255, 0], axis=-1))
    env.renderer.clear_overlay()
    env.renderer.overlays.clear()
    np.testing.assert_array_equal(env.render(), base)
    with pytest.raises(ValueError, match="highlighted_pairs"):
        env.renderer.set_overlay(highlighted_pairs=[(0, 5)])
    with pytest.raises(ValueError, match="polygons"):
        env.renderer.set_overlay(polygons=[(np.zeros((2, 2)), (0, 0, 0))])


def test_human_mode_returns_none_headless():
    env = parallel_env("crossing", render_mode="human", render_size=96)
    env.reset(seed=0)
    assert env.render() is None
    env.step({a: np.zeros(2) for a in env.agents})
    env.close()


def test_render_without_mode_warns():
    env = parallel_env("rvo-pair-si")
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None
