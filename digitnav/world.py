"""Houses, instructions, episodes, splits and streams.

A house is a random connected graph whose nodes each show one digit image. An
episode starts at a node and gives 2 to 4 digits: at every step the next digit
is shown by exactly one neighbour of the node on the path, and after the last
digit the agent should STOP. Every house renders its images through one
visual domain.
"""

from __future__ import annotations

import zlib
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .images import Domain, digits

MAX_INSTRUCTION = 4


@dataclass
class House:
    adjacency: list[list[int]]  # sorted neighbour lists
    image_ids: np.ndarray  # (n,) indices into the digits
    labels: np.ndarray  # (n,)
    domain: Domain
    house_id: str
    rendered: np.ndarray = field(repr=False, default=None)  # (n, 8, 8) images as this domain shows them

    @property
    def size(self) -> int:
        return len(self.adjacency)

    def distances_from(self, node: int) -> np.ndarray:
        dist = np.full(self.size, -1)
        dist[node] = 0
        queue = deque([node])
        while queue:
            u = queue.popleft()
            for v in self.adjacency[u]:
                if dist[v] < 0:
                    dist[v] = dist[u] + 1
                    queue.append(v)
        return dist


@dataclass(frozen=True)
class Episode:
    house: House
    start: int
    path: tuple[int, ...]  # start, v1, ..., vk
    instruction: tuple[int, ...]  # labels of v1..vk

    @property
    def goal(self) -> int:
        return self.path[-1]

    @property
    def max_steps(self) -> int:
        return len(self.instruction) + 3


def make_house(pool: np.ndarray, domain: Domain, rng: np.random.Generator, house_id: str, nodes=(9, 13)) -> House:
    """A random connected graph (a random tree plus extra edges), images drawn from pool."""
    n = int(rng.integers(nodes[0], nodes[1] + 1))
    edges = {tuple(sorted((i, int(rng.integers(0, i))))) for i in range(1, n)}
    for _ in range(n // 2):
        a, b = rng.choice(n, size=2, replace=False)
        edges.add(tuple(sorted((int(a), int(b)))))
    adjacency = [[] for _ in range(n)]
    for a, b in edges:
        adjacency[a].append(b)
        adjacency[b].append(a)
    images, labels = digits()
    ids = rng.choice(pool, size=n, replace=False)
    house = House([sorted(x) for x in adjacency], ids, labels[ids], domain, house_id)
    house.rendered = domain.render(images[ids], rng)
    return house


def make_episode(house: House, rng: np.random.Generator, tries: int = 200) -> Episode | None:
    """A start node and a shortest path of 2-4 hops to the goal whose every step is unambiguous by digit."""
    for _ in range(tries):
        hops = int(rng.integers(2, MAX_INSTRUCTION + 1))
        path = [int(rng.integers(0, house.size))]
        for _ in range(hops):
            u = path[-1]
            options = [v for v in house.adjacency[u] if v not in path]
            if not options:
                break
            v = int(rng.choice(options))
            neighbour_labels = [house.labels[w] for w in house.adjacency[u]]
            if neighbour_labels.count(house.labels[v]) != 1:
                break
            path.append(v)
        # R2R-style: the described path is a shortest path to the goal
        if len(path) == hops + 1 and house.distances_from(path[0])[path[-1]] == hops:
            return Episode(house, path[0], tuple(path), tuple(int(house.labels[v]) for v in path[1:]))
    return None


def episodes_in(house: House, count: int, rng: np.random.Generator) -> list[Episode]:
    out = []
    while len(out) < count:
        episode = make_episode(house, rng)
        if episode is not None:
            out.append(episode)
    return out


# ---- splits and streams ----------------------------------------------------------

SPLIT_FAMILIES = {
    "val_seen": ("gaussian_noise", "brightness", "contrast"),
    "val_unseen": ("salt_pepper", "blur", "occlusion"),
    "test_unseen": ("pixel_shift", "camera"),  # families no val split has
}
SPLIT_POOLS = {"train": "train", "val_seen": "seen", "val_unseen": "unseen", "test_unseen": "unseen"}


@dataclass(frozen=True)
class StreamConfig:
    environments: int = 6  # distinct (house, domain) environments
    rounds: int = 3  # how often each environment recurs
    episodes_per_visit: int = 3
    severities: tuple[int, ...] = (3, 4, 5)


def make_stream(
    split: str, pools: dict[str, np.ndarray], seed: int, config: StreamConfig = StreamConfig()
) -> list[Episode]:
    """Episodes of a split in stream order: environments visited in rounds, in a shuffled order each round."""
    rng = np.random.default_rng([zlib.crc32(split.encode()), seed])
    families = SPLIT_FAMILIES[split]
    houses = []
    for e in range(config.environments):
        domain = Domain(families[e % len(families)], int(rng.choice(config.severities)), seed=seed * 100 + e)
        houses.append(make_house(pools[SPLIT_POOLS[split]], domain, rng, f"{split}-{seed}-{e}"))
    stream: list[Episode] = []
    for _ in range(config.rounds):
        for e in rng.permutation(len(houses)):
            stream += episodes_in(houses[e], config.episodes_per_visit, rng)
    return stream


def training_episodes(pools: dict[str, np.ndarray], count: int, seed: int) -> list[Episode]:
    """Clean houses from the train pool, a few episodes each."""
    rng = np.random.default_rng(seed)
    out: list[Episode] = []
    while len(out) < count:
        house = make_house(pools["train"], Domain(), rng, f"train-{len(out)}")
        out += episodes_in(house, 4, rng)
    return out[:count]
