"""The training objective (training.losses): the plain v-loss by default, per-map weights and
the rendering loss against hand-computed values on tiny inputs."""

from __future__ import annotations

import math

import pytest
import torch

from matview.core.geometry import DOME_RADIUS
from matview.core.maps import to_model_space
from matview.diffusion.denoiser import noisy_input, v_loss, v_target
from matview.diffusion.models import build
from matview.diffusion.schedule import alphas_cumprod, linear_betas, rescale_zero_terminal_snr
from training.losses import LossSettings, TrainingLoss, display_transfer, dome_light_positions, render_loss

ALPHAS = alphas_cumprod(rescale_zero_terminal_snr(linear_betas()))


class FixedV:
    """A 'network' that predicts the same v whatever it is given."""

    def __init__(self, v):
        self.v = v

    def __call__(self, y, t, cond):
        return self.v.expand_as(y)


def one_pixel_material(diffuse, specular=0.0, roughness=0.5):
    maps = torch.zeros(10, 1, 1)
    maps[0:3] = torch.tensor(diffuse).reshape(3, 1, 1)
    maps[3:6] = specular
    maps[6] = roughness
    maps[9] = 1.0
    return maps


def test_the_default_loss_is_the_plain_v_loss_exactly():
    torch.manual_seed(0)
    model = build("tiny", "colocated").eval()
    x0 = torch.rand(2, 10, 16, 16) * 2 - 1
    cond = torch.rand(2, 6, 16, 16) * 2 - 1
    t, noise = torch.tensor([10, 900]), torch.randn(2, 10, 16, 16)
    loss = TrainingLoss()
    total, parts = loss(model, x0, cond, t, noise, alphas_cumprod=ALPHAS)
    assert loss.is_plain
    assert torch.equal(total, v_loss(model, x0, cond, t, noise, alphas_cumprod=ALPHAS))
    assert set(parts) == {"v_loss"}


def test_map_weights_scale_each_maps_squared_error():
    x0, noise = torch.zeros(1, 10, 1, 1), torch.zeros(1, 10, 1, 1)
    v = torch.zeros(1, 10, 1, 1)
    v[0, 6] = 0.5  # roughness error 0.5
    v[0, 7] = 1.0  # one normal channel error 1
    t = torch.tensor([300])
    plain, _ = TrainingLoss()(FixedV(v), x0, None, t, noise, alphas_cumprod=ALPHAS)
    weighted, _ = TrainingLoss({"map_weights": {"roughness": 4, "normals": 2}})(FixedV(v), x0, None, t, noise,
                                                                               alphas_cumprod=ALPHAS)
    assert float(plain) == pytest.approx((0.25 + 1.0) / 10)
    assert float(weighted) == pytest.approx((4 * 0.25 + 2 * 1.0) / 10)


def test_render_loss_of_a_diffuse_pixel_lit_from_above():
    # one pixel at the origin, light and camera straight above: n·wi = n·h = 1, so the render is
    # diffuse + D·G·π/4·F with D = 1/(π α²) (α = r² = 0.25), G = 1 and F at F0 = 0 the
    # renderer's Schlick term 2^(−5.55473 − 6.98316)
    estimate = one_pixel_material([0.2, 0.4, 0.6])[None]
    target = one_pixel_material([0.3, 0.4, 0.1])[None]
    lights = torch.tensor([[[0.0, 0.0, DOME_RADIUS]]])
    specular = 1 / (math.pi * 0.25**2) * math.pi / 4 * 2 ** (-5.55473 - 6.98316)
    expected = sum(((a + specular + 0.01) ** (1 / 2.2) - (b + specular + 0.01) ** (1 / 2.2)) ** 2
                   for a, b in [(0.2, 0.3), (0.4, 0.4), (0.6, 0.1)]) / 3
    assert float(render_loss(estimate, target, lights)[0]) == pytest.approx(expected, rel=1e-5)
    assert float(display_transfer(torch.tensor(0.0))) == pytest.approx(0.01 ** (1 / 2.2))


def test_render_loss_sees_a_roughness_difference_the_diffuse_cannot_hide():
    smooth = one_pixel_material([0.2] * 3, specular=0.04, roughness=0.2)[None]
    rough = one_pixel_material([0.2] * 3, specular=0.04, roughness=0.8)[None]
    lights = torch.tensor([[[0.0, 0.0, DOME_RADIUS]]])
    assert float(render_loss(smooth, rough, lights)[0]) > 1e-3
    assert float(render_loss(smooth, smooth, lights)[0]) == 0.0


def test_the_rendering_loss_adds_to_the_v_loss_with_its_weight_and_x0_estimate():
    torch.manual_seed(1)
    target = one_pixel_material([0.3, 0.5, 0.2], specular=0.04, roughness=0.4)[None]
    x0, noise, t = to_model_space(target), torch.randn(1, 10, 1, 1), torch.tensor([400])
    v = torch.randn(1, 10, 1, 1) * 0.1
    settings = {"render_weight": 2.0, "render_lights": 3}
    total, parts = TrainingLoss(settings)(FixedV(v), x0, None, t, noise, alphas_cumprod=ALPHAS,
                                          generator=torch.Generator().manual_seed(5))
    a = ALPHAS[400].float()
    y = noisy_input(x0, noise, a)
    from matview.core.maps import from_model_space

    estimate = from_model_space(a.sqrt() * y - (1 - a).sqrt() * v)
    lights = dome_light_positions(1, 3, torch.Generator().manual_seed(5))
    expected_render = render_loss(estimate, target, lights).mean()
    expected_v = (v - v_target(x0, noise, a)).square().mean()
    assert float(parts["render_loss"]) == pytest.approx(float(expected_render), rel=1e-6)
    assert float(total) == pytest.approx(float(expected_v + 2.0 * expected_render), rel=1e-6)


def test_dome_lights_lie_on_the_upper_dome():
    lights = dome_light_positions(64, 4, torch.Generator().manual_seed(0))
    assert lights.shape == (64, 4, 3)
    assert torch.allclose(lights.norm(dim=-1), torch.full((64, 4), DOME_RADIUS), atol=1e-5)
    assert (lights[..., 2] >= 0).all() and lights[..., 2].std() > 0.5


@pytest.mark.parametrize("bad", [{"map_weights": {"gloss": 1}}, {"map_weights": {"roughness": -1}},
                                 {"render_weight": -0.1}, {"render_lights": 0}])
def test_bad_loss_settings_are_named(bad):
    with pytest.raises(ValueError, match="map_weights|render"):
        LossSettings(**bad)
