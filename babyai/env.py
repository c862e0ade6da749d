"""BabyAI levels as assetbridge sees them: egocentric RGB views, missions, the bot's demonstrations.

BabyAI (Chevalier-Boisvert et al., ICLR 2019) ships in Farama's `minigrid`. An
episode is a level and a seed: every seed is a new procedurally generated layout,
so reusing what was learned in a domain across episodes is transfer, never
memorising one layout. The agent sees minigrid's 7 x 7-tile egocentric view
rendered as RGB (`RGBImgPartialObsWrapper`, 8 px tiles: 56 x 56 x 3 uint8) and
the mission ("go to the purple box"). A visual domain (`assetbridge.babyai.shifts`)
corrupts that RGB view on every step of an episode; the grid itself is untouched.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from typing import Any

import numpy as np

# A BabyAI level's gymnasium environment (minigrid's, wrapped): minigrid carries no type annotations, and
# the expert reads its grid, agent and mission through the unwrapped environment.
BabyAIEnv = Any

# The benchmark's main level: one room (6 x 6 floor) with the target among 7 distractors, so the
# mission's colour and type decide the goal. MULTI_ROOM: four rooms behind closed doors, longer
# horizons, the target mostly out of view at first (the expert solves 87.5%; no shipped policy yet).
LEVEL = "GoToLocal"
MULTI_ROOM = "GoToObjMazeS4R2"
LEVELS = {
    "GoToLocal": "BabyAI-GoToLocal-v0",
    "GoToLocalS7N4": "BabyAI-GoToLocalS7N4-v0",
    "GoToLocalS6N3": "BabyAI-GoToLocalS6N3-v0",
    "GoTo": "BabyAI-GoTo-v0",
    "GoToObjMazeS4R2": "BabyAI-GoToObjMazeS4R2-v0",
}
TILE = 8  # pixels per grid tile in the rendered view
VIEW = 7  # tiles per side of the egocentric view
# The words of the GoTo family's missions, the policy's vocabulary (index 0 pads).
VOCAB = (
    "<pad>",
    "go",
    "to",
    "the",
    "a",
    "red",
    "green",
    "blue",
    "purple",
    "yellow",
    "grey",
    "key",
    "ball",
    "box",
    "door",
)
ACTIONS = (
    "left",
    "right",
    "forward",
    "pickup",
    "drop",
    "toggle",
)  # minigrid's actions but `done` (never needed: GoTo succeeds on facing the target)
MAX_MISSION = 8
# Seeds (layouts) are disjoint by use: the policy trains on seeds below EVAL_SEEDS, evaluation
# episodes draw from [EVAL_SEEDS, FIT_SEEDS), labelled fits (oracle, shared assets) from FIT_SEEDS up.
SEED_SPAN = 10**8
EVAL_SEEDS, FIT_SEEDS = SEED_SPAN, 2 * SEED_SPAN


def make_env(level: str = LEVEL) -> BabyAIEnv:
    """The level's gymnasium environment with the RGB egocentric view."""
    try:
        import gymnasium as gym
        import minigrid  # noqa: F401  (registers the BabyAI environments)
        from minigrid.wrappers import RGBImgPartialObsWrapper
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError("the BabyAI benchmark needs the [babyai] extra: pip install 'assetbridge[babyai]'") from exc
    if level not in LEVELS:
        raise ValueError(f"unknown level {level!r}; expected one of {sorted(LEVELS)}")
    return RGBImgPartialObsWrapper(gym.make(LEVELS[level]), tile_size=TILE)


def quiet_reset(env: BabyAIEnv, seed: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """env.reset(seed=...) without minigrid's 'Sampling rejected' prints."""
    with contextlib.redirect_stdout(io.StringIO()):
        return env.reset(seed=seed)


def encode_mission(mission: str) -> np.ndarray:
    """Word ids of a mission, (K,) int64; an unknown word is an error, never silently dropped."""
    index = {w: i for i, w in enumerate(VOCAB)}
    words = mission.lower().replace(",", " ").split()
    unknown = [w for w in words if w not in index]
    if unknown:
        raise ValueError(f"mission {mission!r} has words outside the vocabulary: {unknown}")
    if len(words) > MAX_MISSION:
        raise ValueError(f"mission {mission!r} has {len(words)} words; at most {MAX_MISSION}")
    return np.array([index[w] for w in words], dtype=np.int64)


@dataclass(frozen=True)
class Demo:
    """One episode of the bot: the clean views it saw, the mission and its actions."""

    level: str
    seed: int
    mission: str
    views: np.ndarray  # (T, 56, 56, 3) uint8, the clean views before each action
    actions: np.ndarray  # (T,) int64 into ACTIONS
    success: bool
    target_tiles: np.ndarray | None = None  # (T, 49) bool: view tiles holding a visible target (expert demos)

    @property
    def steps(self) -> int:
        return int(len(self.actions))


def bot_demo(level: str, seed: int, env: BabyAIEnv | None = None) -> Demo:
    """The BabyAI bot's episode on (level, seed). Raises if the bot asks for an action outside ACTIONS."""
    from minigrid.utils.baby_ai_bot import BabyAIBot

    env = env or make_env(level)
    obs, _ = quiet_reset(env, seed)
    bot = BabyAIBot(env.unwrapped)
    views: list[np.ndarray] = []
    actions: list[int] = []
    reward, done = 0.0, False
    while not done:
        action = int(bot.replan())
        if action >= len(ACTIONS):
            raise RuntimeError(
                f"the bot chose minigrid action {action} on {level} seed {seed}; expected one of {ACTIONS}"
            )
        views.append(obs["image"])
        actions.append(action)
        obs, reward, terminated, truncated, _ = env.step(action)
        done = terminated or truncated
    return Demo(level, seed, obs["mission"], np.stack(views), np.array(actions, dtype=np.int64), reward > 0)


def tiles(view: np.ndarray) -> np.ndarray:
    """(56, 56, 3) uint8 -> (49, 192) float32 in [0, 1]: one row per tile, row-major."""
    v = view.reshape(VIEW, TILE, VIEW, TILE, 3).transpose(0, 2, 1, 3, 4)
    return (v.reshape(VIEW * VIEW, TILE * TILE * 3) / 255.0).astype(np.float32)
