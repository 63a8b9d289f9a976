"""The admin service: users, robots, patients, care teams, robot schedules and visits."""
