"""``backend_choice.resolve``: explicit choices pass through, "auto" follows the backend, an
unknown choice is refused with the option's name and the known choices."""

import jax
import pytest

from robotics_transformer.film_efficientnet import backend_choice

CHOICES = ("auto", "fast_on_cpu", "fast_elsewhere")


@pytest.mark.parametrize("backend, expected", [("cpu", "fast_on_cpu"), ("gpu", "fast_elsewhere"),
                                               ("tpu", "fast_elsewhere")])
def test_auto_follows_the_backend(monkeypatch, backend, expected):
  monkeypatch.setattr(jax, "default_backend", lambda: backend)
  assert backend_choice.resolve("x", "auto", CHOICES, "fast_on_cpu", "fast_elsewhere") == expected


@pytest.mark.parametrize("backend", ["cpu", "gpu"])
def test_an_explicit_choice_is_kept_on_every_backend(monkeypatch, backend):
  monkeypatch.setattr(jax, "default_backend", lambda: backend)
  for choice in CHOICES[1:]:
    assert backend_choice.resolve("x", choice, CHOICES, "fast_on_cpu", "fast_elsewhere") == choice


def test_an_unknown_choice_names_the_option_and_the_choices():
  with pytest.raises(ValueError, match=r"^resize implementation: expected one of \('auto', "
                     r"'fast_on_cpu', 'fast_elsewhere'\), got 'dense'$"):
    backend_choice.resolve("resize implementation", "dense", CHOICES, "fast_on_cpu",
                           "fast_elsewhere")
