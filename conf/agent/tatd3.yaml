# TATD3: TD3's defaults with two actors trained through min(Q1, Q2).
# Every key and its default lives in tatd3/config.py (AgentConfig); `tatd3 train --help`
# prints them. This file only names the group choice.
