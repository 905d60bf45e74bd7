"""Training augmentation: what each transform changes, and what it must leave alone."""

from __future__ import annotations

import torch

from mmcd_model.data import augment
from mmcd_model.nets import batch_keys as BK


def _batch() -> dict:
    g = torch.Generator().manual_seed(0)
    return {
        BK.RGB: torch.randn(4, 3, 3, 8, 8, generator=g),
        BK.RGB_MASK: torch.ones(4, 3, dtype=torch.bool),
    }


def test_grayscale_makes_the_chosen_images_grey_and_keeps_the_rest():
    batch = _batch()
    grey = augment.apply(batch, augment.Augment(grayscale=1.0), torch.Generator().manual_seed(1))[
        BK.RGB
    ]
    assert torch.allclose(grey, batch[BK.RGB].mean(dim=2, keepdim=True).expand_as(grey))
    half = augment.apply(batch, augment.Augment(grayscale=0.5), torch.Generator().manual_seed(1))[
        BK.RGB
    ]
    flat = half.reshape(12, 3, 8, 8)
    is_grey = torch.tensor([bool((im[0] == im[1]).all() and (im[1] == im[2]).all()) for im in flat])
    untouched = torch.tensor(
        [torch.equal(a, b) for a, b in zip(flat, batch[BK.RGB].reshape(12, 3, 8, 8))]
    )
    assert (
        bool((is_grey ^ untouched).all()) and 0 < int(is_grey.sum()) < 12
    )  # each image one or the other
    assert torch.equal(
        augment.apply(batch, augment.Augment(), torch.Generator())[BK.RGB], batch[BK.RGB]
    )


def test_augmentation_is_a_function_of_the_seed_and_never_touches_masks():
    batch = _batch()
    aug = augment.Augment(color=0.3, grayscale=0.5, shift_px=2)
    a = augment.apply(batch, aug, torch.Generator().manual_seed(7))
    b = augment.apply(batch, aug, torch.Generator().manual_seed(7))
    assert torch.equal(a[BK.RGB], b[BK.RGB]) and a[BK.RGB].shape == batch[BK.RGB].shape
    assert torch.equal(a[BK.RGB_MASK], batch[BK.RGB_MASK])
