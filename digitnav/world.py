"""Houses, panoramas, instructions, episodes, splits and streams (DigitNav-C v2).

A house is a random connected graph whose nodes each show one digit image. At a
node the agent sees a panorama of VIEWS images: the neighbours (navigable) and
distractor views (images of the house that cannot be walked to), in a fixed
order per node, like the views of a real viewpoint. An episode gives 2 to 4
digits: at every step the next digit is shown by exactly one navigable neighbour
of the node on the path, and after the last digit the agent should STOP.

A house renders all its images through one visual domain (an environment-level
shift). Streams visit each domain of a split several times, with a NEW house on
every visit, so reusing what was learned on a domain is transfer between houses,
never memorising one house's images.
"""

from __future__ import annotations

import zlib
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from .images import Domain, digits

MAX_INSTRUCTION = 4
VIEWS = 14  # panorama slots per node: neighbours + distractors


@dataclass
class House:
    adjacency: list[list[int]]  # sorted neighbour lists
    image_ids: np.ndarray  # (n + n_distractors,) indices into the digits; nodes first
    labels: np.ndarray  # (n + n_distractors,)
    domain: Domain
    house_id: str
    panoramas: list[np.ndarray] = field(repr=False)  # per node: (VIEWS,) image rows
    rendered: np.ndarray = field(repr=False)  # (n + n_distractors, 8, 8) as this domain shows them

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

    def right_action(self, t: int) -> int:
        """The expert's action at step t on the described path: a neighbour index, or STOP (= degree)."""
        node = self.path[t]
        neighbours = self.house.adjacency[node]
        return neighbours.index(self.path[t + 1]) if t < len(self.instruction) else len(neighbours)


def make_house(
    pool: np.ndarray, domain: Domain, rng: np.random.Generator, house_id: str, nodes: tuple[int, int] = (9, 13)
) -> House:
    """A random connected graph (a random tree plus extra edges), images drawn from pool, a panorama per node."""
    n = int(rng.integers(nodes[0], nodes[1] + 1))
    edges = {tuple(sorted((i, int(rng.integers(0, i))))) for i in range(1, n)}
    for _ in range(n // 2):
        a, b = rng.choice(n, size=2, replace=False)
        edges.add(tuple(sorted((int(a), int(b)))))
    adjacency: list[list[int]] = [[] for _ in range(n)]
    for a, b in edges:
        adjacency[a].append(b)
        adjacency[b].append(a)
    adjacency = [sorted(x)[: VIEWS - 1] for x in adjacency]
    adjacency = _symmetric(adjacency)
    images, labels = digits()
    extra = VIEWS  # distractor images, never reachable
    ids = rng.choice(pool, size=n + extra, replace=False)
    panoramas = []
    for u in range(n):
        distractors = rng.choice(np.arange(n, n + extra), size=VIEWS - len(adjacency[u]), replace=False)
        slots = np.array([*adjacency[u], *distractors.tolist()])
        panoramas.append(slots[rng.permutation(VIEWS)])
    rendered = domain.render(images[ids], rng)
    house = House(adjacency, ids, labels[ids], domain, house_id, panoramas, rendered)
    return house


def _symmetric(adjacency: list[list[int]]) -> list[list[int]]:
    """Keep an edge only if both ends list it (the degree cap may have cut one side)."""
    return [sorted(v for v in adj if u in adjacency[v]) for u, adj in enumerate(adjacency)]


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
    out: list[Episode] = []
    while len(out) < count:
        episode = make_episode(house, rng)
        if episode is not None:
            out.append(episode)
    return out


# ---- splits and streams ----------------------------------------------------------

# Disjoint corruption families per split; each entry is (family, severity). Chosen by the
# gate (reports/digitnav_gate_probe.md, re-measured in reports/digitnav.md): the frozen
# policy's SR falls to 40-65% and an oracle asset recovers at least half the gap. On this
# policy only the feature-level families pass: the pixel-level ones are either absorbed
# by the encoder's LayerNorm (contrast, brightness, gamma, lighting) or destroy what no
# asset can restore (blur, noise, dead pixels). pixel_shift is the control that no asset
# fixes, kept outside the headline averages.
SPLIT_DOMAINS = {
    "val_seen": (("sensor", 3),),
    "val_unseen": (("crosstalk", 5),),
    "test_unseen": (("camera", 5),),
}
CONTROL_DOMAINS = {"test_unseen": (("pixel_shift", 3),)}
SPLIT_POOLS = {"train": "train", "val_seen": "seen", "val_unseen": "unseen", "test_unseen": "unseen"}
SPLITS = ("val_seen", "val_unseen", "test_unseen")


@dataclass(frozen=True)
class StreamConfig:
    domains_per_family: int = 4  # distinct seeds of each (family, severity): the domains (controls: at most 2)
    visits: int = 6  # visits of each domain, a new house each time
    episodes_per_visit: int = 25
    control: bool = True  # add the split's control domains


@dataclass(frozen=True)
class Visit:
    """One visit of a domain: a house never seen before, walked for a few episodes."""

    index: int
    domain: Domain
    house: House
    episodes: tuple[Episode, ...]
    control: bool = False


def split_domains(split: str, config: StreamConfig, seed: int) -> list[tuple[Domain, bool]]:
    """The split's domains as (Domain, is_control); domain seeds depend on the split and seed only."""
    out = []
    entries = [(e, False) for e in SPLIT_DOMAINS[split]]
    if config.control:
        entries += [(e, True) for e in CONTROL_DOMAINS.get(split, ())]
    for (family, severity), control in entries:
        for k in range(min(2, config.domains_per_family) if control else config.domains_per_family):
            domain_seed = zlib.crc32(f"{split}/{family}/{seed}/{k}".encode()) % 100_000
            out.append((Domain(family, severity, seed=domain_seed), control))
    return out


def make_stream(
    split: str, pools: dict[str, np.ndarray], seed: int, config: StreamConfig = StreamConfig(), house_offset: int = 0
) -> list[Visit]:
    """Visits of a split in stream order: every domain visited `visits` times, rounds shuffled.

    house_offset draws other houses of the same domains (for fitting oracle and labelled
    assets on houses the evaluation never shows).
    """
    rng = np.random.default_rng([zlib.crc32(split.encode()), seed, house_offset])
    domains = split_domains(split, config, seed)
    visits: list[Visit] = []
    for _ in range(config.visits):
        for d in rng.permutation(len(domains)):
            domain, control = domains[d]
            house = make_house(pools[SPLIT_POOLS[split]], domain, rng, f"{split}-{seed}-{house_offset}-{len(visits)}")
            visits.append(
                Visit(len(visits), domain, house, tuple(episodes_in(house, config.episodes_per_visit, rng)), control)
            )
    return visits


def training_episodes(
    pools: dict[str, np.ndarray], count: int, seed: int, domain: Domain | None = None
) -> list[Episode]:
    """Houses from the train pool (clean unless a domain is given), a few episodes each."""
    rng = np.random.default_rng(seed)
    out: list[Episode] = []
    while len(out) < count:
        house = make_house(pools["train"], domain or Domain(), rng, f"train-{len(out)}")
        out += episodes_in(house, 4, rng)
    return out[:count]
