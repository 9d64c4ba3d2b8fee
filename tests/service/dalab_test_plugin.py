"""Runner plugin for worker subprocesses in tests: DA_RUNNER_PLUGINS=dalab_test_plugin."""

from dalab_fake_runner import fake_swap_eval

from service.jobs.runners import register_runner

register_runner("swap_eval", replace=True)(fake_swap_eval)
