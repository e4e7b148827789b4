"""The bundled synthetic set with one motion family held out of training, prepared.

    from bodiff_jax.data.heldout import prepare_heldout_default
    out = prepare_heldout_default("sit_stand")   # out/{train,test,heldout}/ prepared splits

The raw set is `synthetic.ensure_default_set(heldout=family)`: the usual 240 train and 40
test sequences with the family never drawn (no training frame has it), plus 40 ``heldout``
sequences that contain it, generated in the same activity mix otherwise. A model trained on
``train`` is then evaluated on ``test`` (the families it saw) and on ``heldout`` (one it did
not): the gap between the two is how far it generalises to motion outside its training set.
Everything is cached beside the default set (``<cache>/synthetic_v<N>_heldout_<family>`` and
``<cache>/prepared/...``) and made again when the generator changes.
"""

from __future__ import annotations

import os
from pathlib import Path

from bodiff_jax.geometry.body_model import load_body_model
from bodiff_jax.data.synthetic import motion_set as synthetic
from bodiff_jax.data.amass import read_split_file
from bodiff_jax.data.prepare import default_prepared_dir, prepare_dataset

__all__ = ["heldout_split_lists", "prepare_heldout_default"]


def heldout_split_lists(root: str | os.PathLike) -> dict[str, list[str]]:
    """Split -> relative paths of a set written with a held-out family (train, test, heldout).

    Raises ValueError when root has no ``splits/heldout_split.txt`` (not a held-out set)."""

    folder = Path(root) / "splits"
    if not (folder / f"{synthetic.HELDOUT}_split.txt").is_file():
        raise ValueError(f"{folder}: no {synthetic.HELDOUT}_split.txt (not a held-out set)")
    names = (*synthetic.SPLITS, synthetic.HELDOUT)
    return {s: read_split_file(folder / f"{s}_split.txt") for s in names}


def prepare_heldout_default(
    family: str,
    *,
    num_train: int = synthetic.DEFAULT_NUM_TRAIN,
    num_test: int = synthetic.DEFAULT_NUM_TEST,
    num_heldout: int | None = None,
    seed: int = 0,
    config: synthetic.SyntheticConfig | None = None,
    root: str | os.PathLike | None = None,
    out_dir: str | os.PathLike | None = None,
    progress: bool = True,
) -> Path:
    """The prepared set with `family` held out (train, test, heldout splits) -> its folder.

    Generated and prepared on first use; later calls reuse both (the preparation is
    resumable: unchanged sequences are never redone). family: one of
    synthetic.HELDOUT_FAMILIES (ValueError otherwise).
    """

    synthetic.check_heldout(family)
    raw = Path(
        synthetic.ensure_default_set(
            num_train, num_test, seed=seed, config=config, root=root, progress=progress,
            heldout=family, num_heldout=num_heldout,
        )
    )  # fmt: skip
    out = Path(out_dir) if out_dir is not None else default_prepared_dir(raw)
    prepare_dataset(
        raw, load_body_model("default"), out, splits=heldout_split_lists(raw), progress=progress
    )
    return out
