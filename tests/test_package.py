"""The package root's entry points resolve, lazily, to the objects their modules define."""

import importlib
import subprocess
import sys

import rewardgp


def test_every_exported_name_resolves_to_its_module_object():
    for name in rewardgp.__all__:
        module = importlib.import_module(rewardgp._EXPORTS[name])
        assert getattr(rewardgp, name) is getattr(module, name), name
    assert {"RewardGP", "ActiveExperiment", "ActiveRewardLearner", "TabularMDP", "mce_irl"} <= set(rewardgp.__all__)


def test_importing_the_package_imports_no_torch_until_a_name_is_used():
    code = "import sys, rewardgp; assert 'torch' not in sys.modules; rewardgp.RewardGP; assert 'torch' in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
