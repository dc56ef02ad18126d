"""JaxMARL's SMAX (StarCraft-like unit micromanagement) as a team VecEnv of batched copies.

SMAX (Rutherford et al., JaxMARL, https://arxiv.org/abs/2311.10090) reimplements SMAC's
scenarios in JAX. :func:`smax` builds ``HeuristicEnemySMAX`` (the agents against SMAX's
built-in heuristic enemies, SMAC's setting) and steps all copies in one jitted, vmapped call,
resetting each finished copy on its own. It needs the ``smax`` extra (``pip install -e ".[smax]"``).
"""

from __future__ import annotations

import os
import sys
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv, VecMonitor

from sb3_emix.vec_env import TeamInfo

# SMAC rescales its reward so that an episode's largest possible return is 20; SMAX's is
# 1 + won_battle_bonus (the enemies' whole health, then the bonus), so the same scale multiplies
# SMAX's reward by 20 / (1 + won_battle_bonus).
SMAC_MAX_RETURN = 20.0
# XLA's CPU flags for one thread; they act only if set before jax is first imported.
ONE_THREAD_XLA_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def _import_jaxmarl() -> Any:
    """jaxmarl's SMAX module, or one line saying which extra to install."""
    try:
        from jaxmarl.environments.smax import smax_env
    except ImportError as error:
        raise ImportError(
            f'SMAX needs the smax extra (jaxmarl and jax): pip install -e ".[smax]" ({error.msg})'
        ) from None
    return smax_env


def smax_maps() -> list[str]:
    """
    The SMAX scenarios by name (jaxmarl's ``MAP_NAME_TO_SCENARIO``).

    :return: the map names
    """
    return list(_import_jaxmarl().MAP_NAME_TO_SCENARIO)


def draw_battle(
    positions: np.ndarray,
    alive: np.ndarray,
    ally: np.ndarray,
    radius: np.ndarray,
    health: np.ndarray,
    map_size: tuple[float, float],
    pixels: int = 256,
) -> np.ndarray:
    """
    One frame of a battle: each live unit a disc of its radius, allies blue and enemies red, the
    darker the more health it has left (numpy and Pillow, no JAX call per unit).

    :param positions: [U, 2] unit positions in map units
    :param alive: [U] bool
    :param ally: [U] bool, the agents' team
    :param radius: [U] unit radii in map units
    :param health: [U] health left, as a fraction of the unit type's full health
    :param map_size: the map's width and height in map units
    :param pixels: the frame's width in pixels
    :return: [H, W, 3] uint8
    """
    from PIL import Image, ImageDraw

    scale = pixels / map_size[0]
    image = Image.new("RGB", (pixels, int(round(map_size[1] * scale))), (245, 245, 240))
    draw = ImageDraw.Draw(image)
    for (x, y), live, own, r, h in zip(positions, alive, ally, radius, health):
        if not live:
            continue
        shade = int(215 * (1.0 - float(np.clip(h, 0.0, 1.0))))
        colour = (shade, shade, 255) if own else (255, shade, shade)
        cx, cy, cr = x * scale, (map_size[1] - y) * scale, max(r * scale, 2.0)
        draw.ellipse([cx - cr, cy - cr, cx + cr, cy + cr], fill=colour, outline=(40, 40, 40))
    return np.asarray(image)


def _batched_smax(env: Any, n_envs: int, state_scale: np.ndarray | None) -> tuple[Any, Any, tuple]:
    """
    The jitted reset and step of ``n_envs`` copies of a jaxmarl SMAX env, each returning every
    output in one packed float32 array, and the shapes of a team view (obs, state, action mask,
    alive) as reset gives them (traced, not compiled).

    :param env: jaxmarl's ``HeuristicEnemySMAX``
    :param n_envs: copies stepped together
    :param state_scale: the world state's scale (``None``: SMAX's own values)
    :return: ``(reset(key), step(key, states, actions), view shapes)``
    """
    import jax
    import jax.numpy as jnp

    agents, n_allies = list(env.agents), env.num_allies
    scale = None if state_scale is None else jnp.asarray(state_scale)

    def team_view(obs: dict, state: Any) -> tuple:
        avail = env.get_avail_actions(state)
        return (
            jnp.stack([obs[a] for a in agents]),
            # SMAX's cooldowns keep falling below 0 once the weapon is ready: 0 is "ready".
            obs["world_state"] if scale is None else jnp.maximum(obs["world_state"] * scale, 0.0),
            jnp.stack([avail[a] for a in agents]),
            state.state.unit_alive[:n_allies],
        )

    def reset_one(key: Any) -> tuple:
        obs, state = env.reset(key)
        # Reset's scalars are weakly typed, a step's are not: cast, or the first step
        # would compile once more for the states it returns.
        state = jax.tree.map(lambda x: jnp.asarray(x, x.dtype), state)
        return state, team_view(obs, state)

    def step_one(key: Any, state: Any, actions: Any) -> tuple:
        # jaxmarl's MultiAgentEnv.step, keeping the terminal observation it discards.
        key_step, key_reset = jax.random.split(key)
        obs_st, state_st, rewards, dones, _ = env.step_env(key_step, state, dict(zip(agents, actions)))
        obs_re, state_re = env.reset(key_reset)
        done = dones["__all__"]
        state_next = jax.tree.map(lambda x, y: jax.lax.select(done, x, y), state_re, state_st)
        obs_next = jax.tree.map(lambda x, y: jax.lax.select(done, x, y), obs_re, obs_st)
        alive = state_st.state.unit_alive
        allies_left, enemies_left = alive[:n_allies].any(), alive[n_allies:].any()
        battle_over = ~allies_left | ~enemies_left
        return (
            state_next,
            team_view(obs_next, state_next),
            team_view(obs_st, state_st),
            rewards[agents[0]],
            done,
            battle_over,
            ~enemies_left & allies_left,
        )

    def copy_keys(key: Any) -> tuple:
        # The env's next key and one key per copy. Split inside the jitted call: the same
        # numbers as splitting outside, without two more dispatches per step.
        key, sub = jax.random.split(key)
        return key, jax.random.split(sub, n_envs)

    def packed(*parts: Any) -> Any:
        # Every output in one float32 array [n_envs, width] (exact for SMAX's float32
        # observations and rewards and its 0/1 flags): one transfer to numpy a step, not twelve.
        return jnp.concatenate([x.reshape(n_envs, -1).astype(jnp.float32) for x in parts], axis=1)

    def reset_all(key: Any) -> tuple:
        key, keys = copy_keys(key)
        states, view = jax.vmap(reset_one)(keys)
        return key, states, packed(*view)

    def step_all(key: Any, states: Any, actions: Any) -> tuple:
        key, keys = copy_keys(key)
        states, view, terminal_view, *flags = jax.vmap(step_one)(keys, states, actions)
        # flags: reward, done, battle over, won
        return key, states, packed(*view, *terminal_view, *flags)

    shapes = jax.eval_shape(lambda key: jax.vmap(reset_one)(copy_keys(key)[1])[1], jax.random.PRNGKey(0))
    return jax.jit(reset_all), jax.jit(step_all), shapes


class SMAXVecEnv(VecEnv):
    """
    ``n_envs`` copies of one SMAX map against the heuristic enemies, as a team VecEnv.

    Observations are dicts with ``"obs"`` [n_envs, N, O] (each ally's unit-list observation),
    ``"state"`` [n_envs, S] (SMAX's world state), ``"action_mask"`` [n_envs, N, A] (SMAX's
    available actions) and ``"alive"`` [n_envs, N]; actions ``MultiDiscrete([A] * N)``. A dead unit
    is a departed agent: zero observation, only "stop" available, left out of the energy. The
    team reward is SMAX's shared reward times ``20 / (1 + won_battle_bonus)``, SMAC's scale (an
    episode's largest return is 20). An episode ends at the battle's end (terminated: every ally
    or every enemy dead) or after ``max_steps + 1`` steps (truncated: SMAX checks its limit before
    counting the step); its info holds ``terminal_observation``,
    ``terminated``, ``TimeLimit.truncated``, and ``won`` (every enemy dead, an ally alive) also as
    SB3's ``is_success``, so ``EvalCallback`` logs the win rate as ``eval/success_rate``.

    Randomness comes from one JAX key, from ``seed`` (the next reset's) or fresh entropy:
    each reset splits it in two, keeps one half and splits the other into the copies' keys; each
    step does the same, and each copy's step key is split as jaxmarl's own ``step`` splits it
    (one half for the transition, one for the reset of a finished episode).

    The world state is SMAX's scaled into [0, 1] as SMAC scales its state (``state_scale``):
    positions by the map's size, weapon cooldowns by the longest (and those below 0, a ready
    weapon in SMAX, at 0), unit types by the largest. SMAX gives them in map units, seconds and
    type numbers (positions up to 32, cooldowns down to -20), which the mixer's hypernetworks
    would turn into weights 30 times larger than the rest.

    :param map_name: an SMAX scenario (:func:`smax_maps`)
    :param n_envs: copies stepped together
    :param normalize_state: scale the world state into [0, 1] (``False``: SMAX's own values)
    :param env_kwargs: keyword arguments of jaxmarl's ``HeuristicEnemySMAX`` (``max_steps``,
        ``won_battle_bonus``, ``enemy_shoots``, ...)
    """

    render_mode = "rgb_array"
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, map_name: str, n_envs: int = 8, normalize_state: bool = True, **env_kwargs: Any) -> None:
        if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise ValueError(f"n_envs must be a positive integer (env copies), got {n_envs!r}")
        smax_env = _import_jaxmarl()
        if map_name not in smax_env.MAP_NAME_TO_SCENARIO:
            raise ValueError(f"Unknown SMAX map {map_name!r}; the maps are: {', '.join(smax_env.MAP_NAME_TO_SCENARIO)}")
        import jax
        import jax.numpy as jnp
        from jaxmarl.environments.smax.heuristic_enemy_smax_env import HeuristicEnemySMAX

        self._jax, self._jnp = jax, jnp
        self.map_name, self.env_kwargs = map_name, dict(env_kwargs)
        env = HeuristicEnemySMAX(scenario=smax_env.map_name_to_scenario(map_name), **env_kwargs)
        self.smax = env
        self.n_agents = len(env.agents)
        # SMAX checks its time limit before counting the step: an episode lasts up to max_steps + 1.
        self.max_episode_steps = int(env.max_steps) + 1
        self.reward_scale = SMAC_MAX_RETURN / (1.0 + float(env._env.won_battle_bonus))
        # The team env's own settings (vec_env.team_env_settings): units die mid-battle, and the
        # reward is already the team's.
        self.black_death, self.reward_aggregation = True, "sum"
        self.state_scale = self._state_scale(env) if normalize_state else None

        self._reset, self._step, view_shapes = _batched_smax(env, n_envs, self.state_scale)
        self._key = jax.random.PRNGKey(np.random.SeedSequence().generate_state(1)[0])
        self._states: Any = None
        self._actions: np.ndarray | None = None
        obs, state, avail, alive = view_shapes
        obs_dim, state_dim, n_actions = obs.shape[-1], state.shape[-1], avail.shape[-1]
        self.obs_dim = obs_dim
        # Where each observation part lies in a packed view, in team_view's order.
        self._view_fields = [
            ("obs", obs.shape[1:], np.float32),
            ("state", state.shape[1:], np.float32),
            ("action_mask", avail.shape[1:], np.int8),
            ("alive", alive.shape[1:], np.int8),
        ]
        self._view_width = sum(int(np.prod(shape)) for _, shape, _ in self._view_fields)
        observation_space = spaces.Dict(
            {
                "obs": spaces.Box(-np.inf, np.inf, (self.n_agents, obs_dim), np.float32),
                "state": spaces.Box(-np.inf, np.inf, (state_dim,), np.float32),
                "action_mask": spaces.MultiBinary([self.n_agents, n_actions]),
                "alive": spaces.MultiBinary(self.n_agents),
            }
        )
        super().__init__(int(n_envs), observation_space, spaces.MultiDiscrete([n_actions] * self.n_agents))

    @staticmethod
    def _state_scale(env: Any) -> np.ndarray:
        """The factor of each world-state feature that brings it into [0, 1] (SMAX's layout)."""
        game = env._env
        features = list(game.own_features)
        per_unit = np.ones(len(features), dtype=np.float32)
        per_unit[features.index("position_x")] = 1.0 / float(game.map_width)
        per_unit[features.index("position_y")] = 1.0 / float(game.map_height)
        per_unit[features.index("weapon_cooldown")] = 1.0 / float(np.max(game.unit_type_weapon_cooldowns))
        n_units, n_types = game.num_agents, len(game.unit_type_health)
        # After the units' features: each unit's team (0 or 1), then its type number.
        types = np.full(n_units, 1.0 / (n_types - 1), np.float32)
        return np.concatenate([np.tile(per_unit, n_units), np.ones(n_units, np.float32), types])

    def _team_obs(self, flat: np.ndarray) -> dict[str, np.ndarray]:
        """The observation dict from a packed view [n_envs, width] (copies: SB3 writes into them)."""
        obs, start = {}, 0
        for name, shape, dtype in self._view_fields:
            size = int(np.prod(shape))
            obs[name] = flat[:, start : start + size].reshape(self.num_envs, *shape).astype(dtype)
            start += size
        return obs

    def reset(self) -> dict[str, np.ndarray]:
        """Reset every copy, from the key of the last ``seed`` call if any."""
        if self._seeds[0] is not None:
            self._key = self._jax.random.PRNGKey(self._seeds[0])
        self._reset_seeds()
        self._key, self._states, flat = self._reset(self._key)
        obs = self._team_obs(np.asarray(flat))
        self._mask = obs["action_mask"].astype(bool)
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        """
        Send one joint action per copy; an action outside an agent's mask is refused.

        :param actions: [n_envs, N] integer actions
        """
        actions = np.asarray(actions).reshape(self.num_envs, self.n_agents)
        n_actions = self._mask.shape[-1]
        in_mask = np.take_along_axis(self._mask, np.clip(actions, 0, n_actions - 1)[..., None], -1)[..., 0]
        allowed = (actions >= 0) & (actions < n_actions) & in_mask
        if not allowed.all():
            copy, agent = map(int, np.argwhere(~allowed)[0])
            raise ValueError(
                f"Agent {agent} of env copy {copy} took action {int(actions[copy, agent])}, which its action mask "
                f"{self._mask[copy, agent].astype(int).tolist()} forbids: choose among the available actions."
            )
        self._actions = actions.astype(np.int32)

    def step_wait(self) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, list[TeamInfo]]:
        """Step every copy; finished copies are reset and their last observation kept in ``infos``."""
        # numpy actions straight into the jitted call: a jnp.asarray first is one more dispatch.
        self._key, self._states, flat = self._step(self._key, self._states, self._actions)
        flat, width = np.asarray(flat), self._view_width
        obs = self._team_obs(flat[:, :width])
        self._mask = obs["action_mask"].astype(bool)
        rewards, dones, battle_over, won = flat[:, 2 * width :].T
        # New arrays (SB3 and the policy write into what a step returns; a JAX array's view is read-only).
        dones, battle_over, won = dones > 0, battle_over > 0, won > 0
        infos: list[TeamInfo] = [{} for _ in range(self.num_envs)]
        if dones.any():
            terminal = self._team_obs(flat[:, width : 2 * width])
            for i in np.flatnonzero(dones):
                last = {key: value[i] for key, value in terminal.items()}
                if battle_over[i]:
                    # At a true terminal every agent's episode has ended (as for the PettingZoo path).
                    last["alive"] = np.zeros_like(last["alive"])
                infos[i].update(
                    {
                        "terminal_observation": last,
                        "terminated": bool(battle_over[i]),
                        "TimeLimit.truncated": not battle_over[i],
                        "won": bool(won[i]),
                        # SB3's name for it: EvalCallback and the rollout logs report success rates.
                        "is_success": bool(won[i]),
                    }
                )
        return obs, rewards * self.reward_scale, dones, infos

    def close(self) -> None:
        """Nothing to release: the copies live in this process."""

    def get_images(self) -> list[np.ndarray]:
        """
        Each copy's battle as it is now (:func:`draw_battle`; SB3's ``VecEnv.get_images``).

        :return: one [H, W, 3] uint8 frame per copy
        """
        inner = self._states.state
        positions, alive = np.asarray(inner.unit_positions), np.asarray(inner.unit_alive)
        types, health = np.asarray(inner.unit_types), np.asarray(inner.unit_health)
        game = self.smax._env
        radius = np.asarray(game.unit_type_radiuses)[types]
        full = np.asarray(game.unit_type_health)[types]
        ally = np.arange(positions.shape[1]) < game.num_allies
        size = (float(game.map_width), float(game.map_height))
        return [
            draw_battle(positions[i], alive[i], ally, radius[i], health[i] / full[i], size)
            for i in range(self.num_envs)
        ]

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        """
        An attribute of the env (the same for every copy).

        :param attr_name: attribute name
        :param indices: which copies
        """
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        """
        Set an attribute of the env (shared by every copy).

        :param attr_name: attribute name
        :param value: new value
        :param indices: which copies
        """
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list[Any]:
        """
        Call a method of jaxmarl's env, once per copy asked for.

        :param method_name: method name
        :param method_args: positional arguments
        :param indices: which copies
        :param method_kwargs: keyword arguments
        """
        method = getattr(self.smax, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        """
        Gymnasium wrappers do not apply: always ``False``.

        :param wrapper_class: the wrapper class
        :param indices: which copies
        """
        return [False for _ in self._get_indices(indices)]


def smax(
    map_name: str = "3m", n_envs: int = 8, jax_threads: int | None = 1, normalize_state: bool = True, **env_kwargs: Any
) -> VecEnv:
    """
    SMAX's ``map_name`` against the heuristic enemies, ``n_envs`` copies in one jitted step
    (:class:`SMAXVecEnv`), in SB3's ``VecMonitor`` so episodes are counted and logged. Pass it to
    :class:`~sb3_emix.EMIX` (and to ``EMIX.load(path, env=...)``) as any team VecEnv.

    :param map_name: an SMAX scenario, e.g. ``"3m"``, ``"8m"``, ``"2s3z"`` (:func:`smax_maps`)
    :param n_envs: copies stepped together
    :param jax_threads: run JAX on one thread (``1``, the default) or leave XLA's own setting
        (``None``); it acts only if jax has not been imported yet in this process
    :param normalize_state: scale the world state into [0, 1] as SMAC does (:class:`SMAXVecEnv`)
    :param env_kwargs: keyword arguments of jaxmarl's ``HeuristicEnemySMAX``
    :return: the team VecEnv
    """
    if jax_threads not in (1, None):
        raise ValueError(f"jax_threads must be 1 or None (XLA's own setting), got {jax_threads!r}")
    if jax_threads == 1 and "jax" not in sys.modules:
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {ONE_THREAD_XLA_FLAGS}".strip()
    return VecMonitor(SMAXVecEnv(map_name, n_envs, normalize_state, **env_kwargs))
