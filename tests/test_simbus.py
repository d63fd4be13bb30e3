"""simbus.peek_observation agrees with a full decode and refuses other types."""
import pytest
from conftest import TASKS, client, sim_daemon

from resteer import instruction_t, observation_t
from simbus import OBS, peek_observation


def test_peek_matches_decode(url):
    seen = []
    with sim_daemon(url):
        sim = client(url)
        sim.bus.lc.subscribe(OBS, lambda ch, d: seen.append(d))
        o = sim.reset(0, seed=2, instruction=TASKS[5], step_limit=12)
        sim.instruct(TASKS[1], env=0)
        o = sim.wait(lambda: (m := sim.obs.get(0)) and m.instruction == TASKS[1] and m, "switch")
        sim.act(o, [[0.1, 0, 0, 0, 0, 0, 1]] * 10, 10)
        sim.wait(lambda: len(seen) >= 12, "observations")
    for d in seen:
        o = observation_t.decode(d)
        assert peek_observation(d) == (o.sim_id, o.env_id, o.episode_id, o.step, o.episode_over,
                                       o.instruction, o.queued_actions)
    with pytest.raises(ValueError):
        peek_observation(instruction_t().encode())
    with pytest.raises(ValueError):
        peek_observation(seen[0][:40])
