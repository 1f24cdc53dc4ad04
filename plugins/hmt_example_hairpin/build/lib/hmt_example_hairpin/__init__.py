"""Example third-party plugin for hmt: adds the driving task `hairpin` (zone 6). See docs/add-a-driving-task.md."""
