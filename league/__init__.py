"""The league: the checkpoint store, matches, tournaments, ratings."""
