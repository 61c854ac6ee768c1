"""The frozen value types: per-item observation facts stay aligned with the candidate sets."""

import dataclasses

import numpy as np
import pytest

from packbench.types import Candidates, Container, ItemInfo, Observation


def _cands(n=3):
    return Candidates(np.zeros((n, 4), np.float32), np.zeros(n, bool), np.full(n, -1, np.int16),
                      np.full((n, 2), -1, np.int16), 0)


def test_observation__refuses_item_infos_not_aligned_with_the_candidate_sets():
    c, info = _cands(), ItemInfo((), 0.01, 1e-6)
    obs = Observation(heightmap=np.zeros((2, 2), np.float32), points=np.zeros((0, 3), np.float32), candidates=c,
                      container=Container(), dh=0.01, candidates_per_item=(c,), items=(info,))
    assert obs.items[0].volume == 1e-6
    with pytest.raises(ValueError, match="2 item infos for 1 candidate sets"):
        dataclasses.replace(obs, items=(info, info))
    with pytest.raises(dataclasses.FrozenInstanceError):
        info.com_z = 0.0


def test_episode_result__candidate_counts_and_picks_round_trip_and_old_records_load():
    from packbench.types import EpisodeResult

    r = EpisodeResult("blbf", 0, 0.5, 2, 0.6, (0.1, 0.2), "sequence_end", candidate_counts=((30, 95), (12, 12)),
                      picks=((0, 1, 3), (1, 2, 3)))
    back = EpisodeResult.from_json(r.to_json())
    assert back.candidate_counts == ((30, 95), (12, 12)) and back.picks == ((0, 1, 3), (1, 2, 3))
    old = {k: v for k, v in r.to_json().items() if k not in ("candidate_counts", "picks")}
    assert EpisodeResult.from_json(old).candidate_counts == () and EpisodeResult.from_json(old).picks == ()
