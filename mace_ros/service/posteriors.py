"""Posteriors: priors tuned by MACE for one target in one scene version, kept in a bounded LRU cache
so that later requests near that target in that scene are served from them."""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

import torch

from mace_ros.prior.conditioned import TargetConditioned


@dataclass
class Posterior:
    model: TargetConditioned
    scene_version: int
    success_rate: float
    mean_score: float


class PosteriorCache:
    """Targets within `resolution` metres (and rotations within as many radians, about) share an entry;
    an entry is only ever served in the scene version it was tuned in."""

    def __init__(self, size: int, resolution: float):
        self._entries: OrderedDict[tuple, Posterior] = OrderedDict()
        self._lock = threading.Lock()
        self.size = size
        self.resolution = resolution

    def _key(self, target: torch.Tensor, version: int, rotation: torch.Tensor | None) -> tuple:
        r = self.resolution
        turn = () if rotation is None else tuple(round(v / r) for v in rotation.reshape(-1).tolist())
        return (version, *(round(v / r) for v in target.tolist()), *turn)

    def get(self, target: torch.Tensor, version: int, rotation: torch.Tensor | None = None) -> Posterior | None:
        if not self._entries:  # the usual case, and every goal of a batch asks: no key to build
            return None
        key = self._key(target, version, rotation)
        with self._lock:
            post = self._entries.get(key)
            if post is not None:
                self._entries.move_to_end(key)
            return post

    def store(self, target: torch.Tensor, rotation: torch.Tensor | None, post: Posterior) -> None:
        with self._lock:
            self._entries[self._key(target, post.scene_version, rotation)] = post
            self._trim()

    def resize(self, size: int, resolution: float) -> None:
        with self._lock:
            self.size, self.resolution = size, resolution
            self._trim()

    def keep_version(self, version: int) -> None:
        """Drop every posterior tuned in another scene version than `version`."""
        with self._lock:
            for key in [k for k, v in self._entries.items() if v.scene_version != version]:
                del self._entries[key]

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()

    def _trim(self) -> None:
        while len(self._entries) > self.size:
            self._entries.popitem(last=False)
