"""Training-time appearance augmentation changes the image only, as it says."""

import numpy as np
import pytest

from models import geometry
from models.dataset import Augment, Frame, fourier_style, make_sample, real_tone
from models.layout import Layout
from models.types import Objects3D

LAYOUT = Layout()
H, W = LAYOUT.input_height, LAYOUT.input_width


def _image(rng: np.random.Generator) -> np.ndarray:
    """Mid-grey noise with a bright block: nothing clips after a mild restyle."""
    image = rng.normal(110.0, 12.0, (H, W, 3))
    image[60:120, 200:330] += 40.0
    return np.clip(image, 0, 255).astype(np.uint8)


def _amplitude(image: np.ndarray) -> np.ndarray:
    return np.abs(np.fft.rfft2(image.astype(np.float64), axes=(0, 1)))


def test_fourier_style_takes_the_real_frames_low_frequencies_and_keeps_the_rest():
    rng = np.random.default_rng(0)
    image = _image(rng)
    real = np.zeros((1, H, W, 3), np.uint8)
    real[0] = np.linspace(60, 160, W)[None, :, None]  # a left-to-right light gradient
    styled = fourier_style(image, real, np.random.default_rng(1), band=(0.02, 0.02))
    b = int(0.02 * H)
    a_styled, a_image, a_real = _amplitude(styled), _amplitude(image), _amplitude(real[0])
    low = np.ix_(np.r_[0 : b + 1, H - b : H], np.arange(b + 1))
    assert np.allclose(a_styled[low], a_real[low], rtol=0.02, atol=0.02 * a_real[0, 0])
    high = np.ones(a_image.shape, bool)
    high[low] = False
    change = np.linalg.norm(a_styled[high] - a_image[high]) / np.linalg.norm(a_image[high])
    assert change < 0.02  # uint8 rounding only
    # the mean colour is the real frame's, the block's edges stay where they were
    assert np.allclose(styled.mean(axis=(0, 1)), real[0].mean(axis=(0, 1)), atol=1.0)
    edge = np.abs(np.diff(styled.astype(float).mean(axis=2), axis=1)).mean(axis=0)
    assert {199, 329} <= set(np.argsort(edge)[-6:])


def test_fourier_style_with_the_image_itself_is_the_identity():
    image = _image(np.random.default_rng(2))
    styled = fourier_style(image, image[None], np.random.default_rng(3), Augment().fourier_band)
    assert np.abs(styled.astype(int) - image).max() <= 1


def test_real_tone_gives_the_rendering_a_real_frames_spread_and_keeps_its_order():
    rng = np.random.default_rng(6)
    image = _image(rng)
    real = np.clip(rng.normal(100.0, 70.0, (1, H, W, 3)), 0, 255).astype(np.uint8)
    toned = real_tone(image, real, np.random.default_rng(7)).astype(float)
    assert 2.0 * image.std() < toned.std() <= real.std() + 1.0  # towards the real spread
    # a monotone map of each channel: the bright block stays the brightest part
    assert toned[60:120, 200:330].mean() > toned[130:, :].mean() + 20.0


@pytest.mark.parametrize(
    "only",
    [{"fourier_style": 1.0}, {"photometric": 1.0}, {"real_blend": 1.0}, {"real_tone": 1.0}],
    ids=["fourier_style", "photometric", "real_blend", "real_tone"],
)
def test_appearance_augmentation_changes_no_target(only):
    rng = np.random.default_rng(4)
    P = np.array([[362.0, 0.0, 309.3, 23.4], [0.0, 362.0, 96.4, -0.18], [0.0, 0.0, 1.0, 0.005]])
    dims, loc, ry = np.array([[1.5, 1.6, 3.9]]), np.array([[-2.0, 1.7, 14.0]]), np.array([0.4])
    bbox, _ = geometry.projected_box_2d(P, geometry.box_corners(dims, loc, ry), (W, H))
    centre = geometry.bottom_to_center(loc, dims[:, 0])
    objects = Objects3D(
        cls=np.array([0]), score=np.ones(1), bbox=bbox, dims=dims, location=loc, rotation_y=ry,
        alpha=geometry.rotation_y_to_alpha(ry, centre[:, 0], centre[:, 2]),
    )  # fmt: skip
    frame = Frame(image=_image(rng), objects=objects, dontcare=np.zeros((0, 4)), P=P)
    real = np.stack([_image(rng) // 2 + 30 for _ in range(2)])
    only_style = Augment(**({"flip": 0.0, "scale_shift": 0.0} | only))
    plain = make_sample(frame, LAYOUT, np.random.default_rng(5), None)
    styled = make_sample(frame, LAYOUT, np.random.default_rng(5), only_style, real)
    assert set(plain) == set(styled)
    for name in plain:
        if name != "image":
            assert np.array_equal(plain[name], styled[name]), name
    assert not np.array_equal(plain["image"], styled["image"])


def test_ranges_from_json_lists_are_tuples():
    augment = Augment(fourier_band=[0.01, 0.03], scale_range=[0.8, 1.2])  # type: ignore[arg-type]
    assert augment.fourier_band == (0.01, 0.03) and augment.scale_range == (0.8, 1.2)


def test_fourier_style_is_the_full_fft_swap_to_rounding():
    """The windowed transform gives what swapping amplitudes in full FFTs gives."""
    rng = np.random.default_rng(6)
    image, real = _image(rng), np.stack([_image(rng) // 2 + 40 for _ in range(3)])
    for seed in range(5):
        styled = fourier_style(image, real, np.random.default_rng(seed), band=(0.005, 0.05))
        draw = np.random.default_rng(seed)  # the same draws: band, then the real frame
        b = max(1, int(draw.uniform(0.005, 0.05) * min(H, W)))
        target = real[int(draw.integers(len(real)))]
        spectrum = np.fft.rfft2(image.astype(np.float64), axes=(0, 1))
        low = np.ix_(np.r_[0 : b + 1, H - b : H], np.arange(b + 1))
        swapped = spectrum.copy()
        swapped[low] = _amplitude(target)[low] * np.exp(1j * np.angle(spectrum[low]))
        full = np.fft.irfft2(swapped, s=(H, W), axes=(0, 1))
        expected = np.clip(np.rint(full), 0, 255)
        assert np.abs(styled - expected).max() <= 1 and np.mean(styled != expected) < 1e-3
