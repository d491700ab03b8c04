"""The tiny training config the twin tests share (a uniquely named module: `conftest` is ambiguous)."""

# Small network and few epochs: the tests check behaviour, the benchmark checks the paper's size.
TINY = {
    "n_obs": 32,
    "hidden_enc": [32, 32],
    "hidden_dec": [32, 32],
    "epochs": 80,
    "val_parts": 8,
    "batch_size": 64,
}
