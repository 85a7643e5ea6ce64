"""Our model: the feature pipeline and estimator that generalise best to unseen wearers.

(Placeholder until the research lands: raw frames and a standardised MLP.)
"""

from __future__ import annotations

from typing import Any

from uwbposed.features import FeatureSpec


def ours_spec(n_pairs: int) -> FeatureSpec:
    return FeatureSpec(name="raw", n_pairs=n_pairs, window=1)


def build_ours(seed: int = 0) -> Any:
    from sklearn.neural_network import MLPClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    return make_pipeline(StandardScaler(), MLPClassifier((64,), max_iter=500, random_state=seed))
