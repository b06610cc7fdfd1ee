"""ScenarioTreeNLP: the data every solver of the NLP is built from, against the objects it
was built from."""

import numpy as np
import torch

import torchship as ts


def test_nlp_data_matches_the_model_and_the_obstacles():
    mission = ts.Mission.paper(0)
    mpc = ts.ScenarioTreeMPC.paper(mission)
    nlp = mpc.nlp
    P = np.random.default_rng(0).uniform(-5.0, 45.0, (50, 2))
    h, dh = nlp.obstacles(P)
    for j, ob in enumerate(mission.obstacles):
        h_ref, g_ref = ob.h_and_grad(torch.as_tensor(P))
        assert np.allclose(h[:, j], h_ref.numpy(), rtol=0, atol=1e-13)
        assert np.allclose(dh[:, j], g_ref.numpy(), rtol=0, atol=1e-13)
    x = np.random.default_rng(1).normal(size=(7, 6))
    a = np.random.default_rng(2).uniform(0.0, 2.0, (7, 3))
    ref = mpc.vessel.step(torch.as_tensor(x), torch.as_tensor(a), mpc.dt).numpy()
    assert np.allclose(nlp.step(x, a), ref, rtol=0, atol=1e-12)
    # the paper's tree: f2 dead in scenario 1 and f3 in scenario 2 after the shared first input
    dead = nlp.dead_inputs()
    node = mpc.tree.node_index
    assert not dead[node[0, 0]].any()
    assert dead[node[1, 5]].tolist() == [False, True, False] and dead[node[2, 5]].tolist() == [False, False, True]
    assert nlp.masks.shape == (3, mpc.tree.horizon, 3)
