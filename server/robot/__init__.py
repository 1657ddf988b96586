"""The robot link: its wire protocol and key, the console's network plant, and the
reference driver (`fake-robot`)."""
