from packbench.env.core import PackingCore
from packbench.env.factory import env_config_for, make_core


def test_make_core__builds_one_core_from_a_dataset_or_its_folder(blockout_dataset):
    over = {"sim": {"mode": "kinematic"}, "buffer_size": 2}
    for given in (blockout_dataset, str(blockout_dataset.root)):
        core = make_core(given, over)
        try:
            assert isinstance(core, PackingCore) and core.cfg == env_config_for(blockout_dataset, over)
            assert core.dataset.content_hash == blockout_dataset.content_hash
        finally:
            core.close()
