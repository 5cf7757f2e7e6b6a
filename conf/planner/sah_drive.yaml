# SAH-Drive hybrid planner: not implemented yet (its own issue)
name: sah_drive
