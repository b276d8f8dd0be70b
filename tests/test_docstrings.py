"""The examples in the docstrings run and print what they say."""

import doctest

import pytest

import rssm_mpc.models.rssm
import rssm_mpc.planners.cem
import rssm_mpc.planners.random_shooting


@pytest.mark.parametrize("module", [rssm_mpc.models.rssm, rssm_mpc.planners.cem, rssm_mpc.planners.random_shooting])
def test_docstring_examples(module):
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0
