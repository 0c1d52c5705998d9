import numpy as np
import scipy.linalg

import consensus_env as ce


def test_paper_d_matches_expm() -> None:
    sc = ce.make_scenario("paper-d")
    tr = ce.simulate(sc, None, horizon=10.0, dt=0.01)
    a = np.array([[-1.0, 1.0, 0.0], [1.0, -1.5, 1.0], [0.0, 1.0, -1.0]])
    exact = scipy.linalg.expm(a * 10.0) @ np.array([0.2, 0.4, 1.2])
    assert tr.x.shape == (1001, 3)
    np.testing.assert_allclose(tr.x[-1], exact, rtol=1e-9)
