"""The naughty Dubins car simulator (paper Sec. 5, Appendix D)."""
