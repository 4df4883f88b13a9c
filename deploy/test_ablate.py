"""Unit tests of deploy/ablate.py's bookkeeping (deploy/test.sh runs them): the config it writes for an
arm, the standard errors of its table, when a run counts as finished, and the refusal to report a run
made with other settings under an arm's name.

    .venv/bin/python -m unittest discover -s deploy -p 'test_*.py'
"""
import json
import math
import os
import tempfile
import unittest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser, published as tomli
    import tomli as tomllib

import ablate


class AblateTest(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.dir = self.tmp.name

    def tearDown(self):
        self.tmp.cleanup()

    def test_an_arms_config_is_the_base_overlay_plus_its_overrides(self):
        path = os.path.join(self.dir, "c.toml")
        base = {"preset": "quick", "model": {"memory": 4, "dropout": 0.1}, "optim": {"lr": 1e-05}}
        ablate.write_config(path, base,
                            {"model": {"dropout": 0.0}, "env": {"rooms": ["FloorPlan2"], "clip_rewards": False}}, 7)
        with open(path, "rb") as f:
            c = tomllib.load(f)
        self.assertEqual(c["preset"], "quick")
        self.assertEqual(c["run"], {"seed": 7})
        self.assertEqual(c["model"], {"memory": 4, "dropout": 0.0})
        self.assertEqual(c["optim"], {"lr": 1e-05})
        self.assertEqual(c["env"], {"rooms": ["FloorPlan2"], "clip_rewards": False})
        self.assertEqual(base["model"], {"memory": 4, "dropout": 0.1}, "the base is not changed")

    def test_nested_tables_get_dotted_headers(self):
        text = ablate.toml_text({"preset": "quick", "zenoh": {"max_message_bytes": 9, "actor": {"mode": "client"}}})
        self.assertEqual(tomllib.loads(text), {"preset": "quick", "zenoh": {"max_message_bytes": 9,
                                                                             "actor": {"mode": "client"}}})
        self.assertIn("[zenoh.actor]", text)

    def test_mean_and_standard_error_over_seeds(self):
        m, se = ablate.mean_se([1.0, 2.0, None, 3.0])
        self.assertAlmostEqual(m, 2.0)
        self.assertAlmostEqual(se, math.sqrt(1.0 / 3.0))
        self.assertEqual(ablate.mean_se([5.0]), (5.0, None))
        self.assertEqual(ablate.mean_se([]), (None, None))
        self.assertEqual(ablate.fmt(61.66, 0.94), "61.7 ± 0.9")

    def test_a_run_is_finished_only_at_its_budget(self):
        run = os.path.join(self.dir, "run")
        self.assertFalse(ablate.finished(run))
        os.makedirs(run)
        with open(os.path.join(run, "config.toml"), "w") as f:
            f.write("[a3c]\ntotal_frames = 1000\n")
        for frames, done in [(999, False), (1000, True), (1004, True)]:
            with open(os.path.join(run, "summary.json"), "w") as f:
                json.dump({"frames": frames}, f)
            self.assertEqual(ablate.finished(run), done, frames)

    def test_a_run_made_with_other_settings_is_refused(self):
        record = {"arm": "a", "seed": 0, "base": {"preset": "quick"}, "overrides": {"model": {"dropout": 0.0}},
                  "local_actors": 1}
        ablate.check_record(self.dir, record)  # nothing recorded yet
        with open(os.path.join(self.dir, "arm.json"), "w") as f:
            json.dump(record, f)
        ablate.check_record(self.dir, dict(record))
        changed = dict(record, overrides={"model": {"dropout": 0.1}})
        with self.assertRaises(SystemExit) as e:
            ablate.check_record(self.dir, changed)
        self.assertIn('overrides: {"model": {"dropout": 0.0}} -> {"model": {"dropout": 0.1}}', str(e.exception))
        self.assertIn("new name", str(e.exception))
        with open(os.path.join(self.dir, "arm.json"), "w") as f:
            f.write("{")
        with self.assertRaises(SystemExit) as e:
            ablate.check_record(self.dir, record)
        self.assertIn("unreadable", str(e.exception))


if __name__ == "__main__":
    unittest.main()
