"""Unit tests of deploy/bench_room_build.py's parsing and table (deploy/test.sh runs them): the
build's summary lines of binaries with and without per-stage times, and the ratio of the medians.

    .venv/bin/python -m unittest discover -s deploy -p 'test_*.py'
"""
import unittest

import bench_room_build as bench

NEW = (
    "built 2 room(s) (2160 states) in 30.5 s, skipped 0 up to date, replaced 0 stale; files in /tmp/x\n"
    "ms per view: render 2.10, boxes 0.12, encoder 7.90 (CPU, summed over workers); goals 0.01, "
    "write 0.02, setup 0.40; wall 7.05\n"
)
OLD = "built 2 room(s) (2160 states) in 61.0 s, skipped 0 up to date, replaced 0 stale; files in /tmp/y\n"


class BenchRoomBuildTest(unittest.TestCase):
    def test_the_stage_line_is_read_when_there_is_one(self):
        views, stages = bench.parse_summary(NEW)
        self.assertEqual(views, 2160)
        self.assertEqual(stages, {"render": 2.1, "boxes": 0.12, "encoder": 7.9, "goals": 0.01,
                                  "write": 0.02, "setup": 0.4})
        self.assertEqual(bench.parse_summary(OLD), (2160, {}))

    def test_output_without_the_built_line_is_an_error_that_shows_it(self):
        with self.assertRaises(ValueError) as e:
            bench.parse_summary("error: no rooms\n")
        self.assertIn("error: no rooms", str(e.exception))

    def test_the_ratios_are_old_over_new_of_the_medians(self):
        rows = [
            ("old", 1, 1000, 20.0, 40.0, {}),
            ("new", 1, 1000, 10.0, 16.0, bench.parse_summary(NEW)[1]),
            ("new", 2, 1000, 12.0, 24.0, {}),
            ("old", 2, 1000, 22.0, 44.0, {}),
        ]
        lines = bench.table(rows)
        self.assertEqual(len(lines), 2 + 4 + 1)
        self.assertIn("| new | 1 | 1000 | 10.0 | 10.00 | 16.00 | 2.10 | 0.12 | 7.90 |", lines[3])
        self.assertIn("| - | - |", lines[2])
        # Medians: old wall 21 ms, new 11 ms; CPU 42 against 20.
        self.assertIn("wall per view 1.91x, CPU per view 2.10x", lines[-1])


if __name__ == "__main__":
    unittest.main()
