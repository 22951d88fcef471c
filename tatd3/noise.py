"""Behaviour noise in time: colored (pink) noise for exploration (Eberhard et al., "Pink
Noise Is All You Need: Colored Noise Exploration in Deep Reinforcement Learning", ICLR 2023).

A member with ``agent.noise_type=pink`` draws, at each episode's start, one sequence per
action dimension as long as the env's episode limit, whose power falls as 1/f (``beta`` 1;
0 is white noise, TD3's Gaussian; 2 red, Brownian), scaled to unit variance, and adds
``sigma`` times step t's value to the policy's action at step t. Its correlation in time
moves the walker further in one direction than white noise of the same variance does.
"""

from __future__ import annotations

import numpy as np

PINK = 1.0


def colored_noise(beta: float, steps: int, dims: int, rng: np.random.Generator) -> np.ndarray:
    """``(steps, dims)``: ``dims`` independent sequences with power ~ 1/f^beta, each of zero
    mean and unit variance over its ``steps``: Gaussian Fourier coefficients scaled by
    f^(-beta/2) (the lowest frequency 1/steps, no constant term) and transformed back."""
    assert steps >= 2, "a colored sequence needs at least 2 steps"
    freqs = np.fft.rfftfreq(steps)[1:]
    scale = freqs ** (-beta / 2.0)
    coeffs = np.zeros((dims, len(freqs) + 1), np.complex128)
    coeffs[:, 1:] = (rng.standard_normal((dims, len(freqs)))
                     + 1j * rng.standard_normal((dims, len(freqs)))) * scale  # fmt: skip
    if steps % 2 == 0:
        coeffs[:, -1] = coeffs[:, -1].real  # the Nyquist term of an even length is real
    x = np.fft.irfft(coeffs, n=steps, axis=-1)
    x -= x.mean(axis=-1, keepdims=True)
    x /= x.std(axis=-1, keepdims=True)
    return x.T.astype(np.float32)
