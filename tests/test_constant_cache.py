"""constant_cache: built once per arguments eagerly, traced through under torch.compile."""

import warnings

import torch

from hoe_train.constant_cache import constant_cache


def test_built_once_eagerly_and_traced_under_compile():
    calls = []

    @constant_cache(maxsize=4)
    def ones(n: int, device: torch.device) -> torch.Tensor:
        calls.append(n)
        return torch.ones(n, device=device)

    cpu = torch.device("cpu")
    assert ones(3, cpu) is ones(3, cpu) and calls == [3]
    fn = torch.compile(lambda x: x + ones(3, x.device), backend="aot_eager", fullgraph=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.testing.assert_close(fn(torch.zeros(3)), torch.ones(3))
    assert len(calls) == 2  # the builder itself was traced, not the cache
    assert not [w for w in caught if "lru_cache" in str(w.message)]
    ones.cache_clear()
    ones(3, cpu)
    assert len(calls) == 3
