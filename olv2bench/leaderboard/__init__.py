"""The leaderboard: many entries scored side by side, with paired bootstrap intervals."""
