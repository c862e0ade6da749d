"""A reactive expert for GoTo missions: labels a policy that remembers only its last actions can copy.

The BabyAI bot plans with its memory of everything it has seen in the episode, so when the
target is out of view its action depends on things the current view does not show (where it
saw the target ten steps ago, which rooms it has explored). A policy that sees the current
view and its last `HISTORY` actions cannot reproduce such labels, and imitating them teaches
it to guess (reports/babyai.md: about 50% clean SR on GoToLocal). This expert acts on what the
view shows:

- **a target is visible** (a cell matching the mission inside the agent's field of view, walls
  and closed doors occluding as minigrid renders them): the first action of a shortest path,
  over (cell, heading) states, to a state facing that target, through open cells only (a closed
  door right ahead is opened first; one further along blocks the path, and the search rule takes over);
- **no target is visible**: a fixed search that the last actions determine. Walk forward until
  the cell ahead is blocked, then turn left; after three left turns in a row (a look around
  that saw nothing) walk forward again. A closed door ahead is opened (`toggle`), an open one
  walked through. A path that had to turn right round an obstacle (and so lost sight of the
  target) is finished as a sidestep: after right, forward comes left.

Every label is thus a function of the current view (where the targets are, what is ahead) and
of the last three actions, which the policy receives. The expert uses the true grid only to
find the shortest path to a target it can see, which the policy can read off the same view.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from .env import BabyAIEnv, Demo

LEFT, RIGHT, FORWARD, TOGGLE = 0, 1, 2, 5
_STEP = ((1, 0), (0, 1), (-1, 0), (0, -1))  # minigrid's headings: right, down, left, up


def _passable(cell: Any) -> bool:  # a minigrid WorldObj, or None for an empty cell
    return cell is None or cell.can_overlap()


def _closed_door(cell: Any) -> bool:
    return cell is not None and cell.type == "door" and not cell.is_open and not cell.is_locked


def _seen(env: BabyAIEnv) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    u = env.unwrapped
    _, vis = u.gen_obs_grid()
    out: list[tuple[tuple[int, int], tuple[int, int]]] = []
    for x, y in u.instrs.desc.obj_poss:
        rel = u.relative_coords(x, y)
        if rel is not None and vis[rel[0], rel[1]]:
            out.append(((int(x), int(y)), (int(rel[0]), int(rel[1]))))
    return out


def visible_targets(env: BabyAIEnv) -> list[tuple[int, int]]:
    """Grid positions of the mission's targets the agent sees now (minigrid's visibility mask)."""
    return [grid for grid, _ in _seen(env)]


def target_tiles(env: BabyAIEnv) -> np.ndarray:
    """(49,) bool over the view's tiles (row-major, as `env.tiles` orders them): which hold a visible
    target. A training-time signal only (the policy learns to ground the mission with it); no
    evaluation reads it."""
    from .env import VIEW

    mask = np.zeros(VIEW * VIEW, dtype=bool)
    for _, (vx, vy) in _seen(env):
        mask[vy * VIEW + vx] = True
    return mask


def _path_action(env: BabyAIEnv, targets: list[tuple[int, int]]) -> int | None:
    """First action of a shortest (cell, heading) path to a state facing one of `targets`;
    a closed door right ahead is opened (toggle); closed doors further along block. Ties go to forward,
    then left, then right."""
    u = env.unwrapped
    grid = u.grid
    goal = set(targets)
    start = (int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir))
    first: dict[tuple[int, int, int], int | None] = {start: None}
    queue = deque([start])
    while queue:
        x, y, d = queue.popleft()
        dx, dy = _STEP[d]
        fx, fy = x + dx, y + dy
        if (fx, fy) in goal:
            return first[(x, y, d)] if first[(x, y, d)] is not None else FORWARD
        moves: list[tuple[int, tuple[int, int, int]]] = []
        if 0 <= fx < grid.width and 0 <= fy < grid.height:
            ahead = grid.get(fx, fy)
            if _passable(ahead):
                moves.append((FORWARD, (fx, fy, d)))
            elif _closed_door(ahead) and (x, y, d) == start:
                return TOGGLE
        moves += [(LEFT, (x, y, (d - 1) % 4)), (RIGHT, (x, y, (d + 1) % 4))]
        for action, state in moves:
            if state not in first:
                first[state] = action if first[(x, y, d)] is None else first[(x, y, d)]
                queue.append(state)
    return None


def search_action(env: BabyAIEnv, history: list[int]) -> int:
    """The no-target-in-view rule: a function of the cell ahead and the last three actions."""
    u = env.unwrapped
    fx, fy = (int(v) for v in u.front_pos)
    ahead = u.grid.get(fx, fy)
    if _closed_door(ahead):
        return TOGGLE
    if history[-2:] == [RIGHT, FORWARD]:
        return LEFT  # a sidestep the path began (right, forward) ends facing the old heading
    blocked = not _passable(ahead)
    turning = len(history) >= 1 and history[-1] == LEFT
    looked_around = len(history) >= 3 and all(a == LEFT for a in history[-3:])
    if blocked:
        return LEFT
    if turning and not looked_around:
        return LEFT
    return FORWARD


def expert_action(env: BabyAIEnv, history: list[int]) -> int:
    """The reactive expert's action in the environment's current state, given the actions taken so far."""
    targets = visible_targets(env)
    if targets:
        action = _path_action(env, targets)
        if action is not None:
            return action
    return search_action(env, history)


def expert_episode(
    env: BabyAIEnv, seed: int, max_steps: int | None = None
) -> tuple[list[np.ndarray], list[int], bool, list[np.ndarray]]:
    """The expert drives one episode from reset(seed): (views, actions, success, target tiles per step)."""
    from .env import quiet_reset

    obs, _ = quiet_reset(env, seed)
    views: list[np.ndarray] = []
    actions: list[int] = []
    masks: list[np.ndarray] = []
    done, reward = False, 0.0
    while not done:
        a = expert_action(env, actions)
        masks.append(target_tiles(env))
        views.append(obs["image"])
        actions.append(a)
        obs, reward, terminated, truncated, _ = env.step(a)
        done = terminated or truncated or (max_steps is not None and len(actions) >= max_steps)
    return views, actions, bool(reward > 0), masks


def expert_demo(level: str, seed: int, env: BabyAIEnv | None = None) -> Demo:
    """The reactive expert's episode on (level, seed) as an `env.Demo` (clean views, its actions)."""
    from .env import make_env

    env = env or make_env(level)
    views, actions, success, masks = expert_episode(env, seed)
    mission = env.unwrapped.mission
    return Demo(level, seed, mission, np.stack(views), np.array(actions, dtype=np.int64), success, np.stack(masks))
