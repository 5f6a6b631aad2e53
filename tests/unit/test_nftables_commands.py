"""Which nft command lines go to libnftables, and as what (channel.nftables.commands_of)."""

from channel.nftables import commands_of


def test_a_script_on_standard_input_is_the_librarys_input():
    assert commands_of(["nft", "-f", "-"], "table inet x {}\n") == "table inet x {}\n"


def test_a_command_is_its_words():
    assert commands_of(["nft", "list", "table", "ip", "filter"], None) == \
        "list table ip filter\n"


def test_other_options_are_left_to_the_program():
    assert commands_of(["nft", "-j", "list", "ruleset"], None) is None
    assert commands_of(["nft", "-f", "/etc/nftables.conf"], None) is None
