"""The broadcast-mode dry run's shared radio channel (sim/radio.py) over real UDP sockets."""

from __future__ import annotations

import asyncio

import pytest

from sim.radio import RadioChannel
from sim.udp import UdpSocket


async def test_the_ground_reaches_every_vehicle_each_copy_lost_on_its_own_and_a_cut_silences_it() -> None:
    now = [0.0]
    radio = RadioChannel(loss=0.3, seed=4, clock=lambda: now[0])
    radio.open()
    heard: dict[int, list[bytes]] = {k: [] for k in range(3)}
    up: list[bytes] = []
    ground = UdpSocket(lambda d, a: up.append(d))
    ground.open("127.0.0.1", 0)
    vehicles = []
    try:
        for k in range(3):
            s = UdpSocket(lambda d, a, k=k: heard[k].append(d))
            s.open("127.0.0.1", 0)
            vehicles.append(s)
            s.sendto(b"hello %d" % k, ("127.0.0.1", radio.air_port))  # a vehicle side is heard once it speaks
        ground.sendto(b"first", ("127.0.0.1", radio.ground_port))
        await asyncio.sleep(0.1)
        assert up == []  # the vehicles spoke before the ground side did: nobody to pass it to yet
        for k in range(200):
            ground.sendto(b"%d" % k, ("127.0.0.1", radio.ground_port))
            if k % 20 == 0:
                await asyncio.sleep(0.01)
        await asyncio.sleep(0.2)
        counts = [len(h) for h in heard.values()]
        assert all(100 < c < 180 for c in counts), counts  # about 70 % of 201 each
        assert len({tuple(h) for h in heard.values()}) == 3  # each vehicle lost other copies
        st = radio.stats
        assert st.down_datagrams == 201 and st.delivered + st.lost == 3 * 201
        vehicles[0].sendto(b"report", ("127.0.0.1", radio.air_port))
        await asyncio.sleep(0.1)
        assert up[-1] == b"report"  # the uplink reaches the ground side
        radio.cut(10.0, 5.0)
        now[0] = 12.0
        before = [len(h) for h in heard.values()]
        for _ in range(20):
            ground.sendto(b"during", ("127.0.0.1", radio.ground_port))
        await asyncio.sleep(0.1)
        assert [len(h) for h in heard.values()] == before and radio.stats.cut == 20
        now[0] = 15.0  # the cut is over
        radio.loss = 0.0
        ground.sendto(b"after", ("127.0.0.1", radio.ground_port))
        await asyncio.sleep(0.1)
        assert all(h[-1] == b"after" for h in heard.values())
    finally:
        for s in vehicles:
            s.close()
        ground.close()
        radio.close()


def test_a_radio_refuses_nonsense() -> None:
    with pytest.raises(ValueError):
        RadioChannel(loss=1.0)
    with pytest.raises(ValueError, match="clock"):
        RadioChannel().cut(0.0, 1.0)
