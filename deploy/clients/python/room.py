"""A `.room` file and the robot in it: the simulator a real robot would be.

Written from the environment contract (shared/spec/ENVIRONMENT.md), not from
sweep's Rust code, so that this client checks the server rather than
mirroring it.
"""

from collections import deque

# Headings clockwise from north, as the proto's Heading enum numbers them.
HEADINGS = "NESW"
MARKERS = {"^": 0, ">": 1, "v": 2, "<": 3}
# (row, col) step of `forward` per heading; north is row - 1.
DELTAS = [(-1, 0), (0, 1), (1, 0), (0, -1)]

FORWARD, LEFT, RIGHT = 0, 1, 2


class RoomError(ValueError):
    """A `.room` file that is not a valid room; the message is `file:line:col: why`."""


class Room:
    """The grid, the base and the start heading of a `.room` file."""

    def __init__(self, obstacle, base, heading, name):
        self.obstacle = obstacle  # list of rows of bools
        self.rows = len(obstacle)
        self.cols = len(obstacle[0])
        self.base = base  # (row, col)
        self.heading = heading  # 0..4, index into HEADINGS
        self.name = name
        self.free_cells = sum(not c for row in obstacle for c in row)

    @staticmethod
    def read(path):
        # Bytes, not text mode: universal newlines would make a lone "\r" a
        # line break, where the spec makes it a bad character.
        with open(path, "rb") as f:
            data = f.read()
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as e:
            good = data[: e.start]
            line = good.count(b"\n") + 1
            col = len(good[good.rfind(b"\n") + 1 :].decode("utf-8")) + 1
            raise RoomError(
                f"{path}:{line}:{col}: not UTF-8 text: a room file is plain text"
            ) from None
        return Room.parse(text, str(path))

    @staticmethod
    def parse(text, name):
        def fail(line, col, why):
            where = f"{name}:{line}:{col}" if line else name
            raise RoomError(f"{where}: {why}")

        grid, lines, base, blank = [], [], None, None
        for number, line in enumerate(text.split("\n"), start=1):
            line = line.removesuffix("\r")
            if line.startswith(";"):
                continue
            # Only trailing blank lines are ignored; spaces and tabs alone
            # make a line blank.
            if not line.strip(" \t"):
                blank = blank or number
                continue
            if blank:
                fail(blank, 1, "blank line inside the grid" if grid
                     else "blank line before the grid")
            row = []
            for col, ch in enumerate(line, start=1):
                if ch == "#":
                    row.append(True)
                elif ch == ".":
                    row.append(False)
                elif ch in MARKERS:
                    if base:
                        fail(number, col, "second base marker: a room has one base")
                    base = (len(grid), col - 1, MARKERS[ch], number, col)
                    row.append(False)
                else:
                    fail(number, col, f"unexpected character {ch!r}")
            if grid and len(row) != len(grid[0]):
                fail(number, min(len(row), len(grid[0])) + 1,
                     f"row length is {len(row)}, expected {len(grid[0])}")
            grid.append(row)
            lines.append(number)
        if not grid:
            fail(None, None, "empty: the file has no grid rows")
        if not base:
            fail(None, None, "no base: mark the start cell with '^', '>', 'v' or '<'")
        rows, cols = len(grid), len(grid[0])
        for r in range(rows):
            for c in range(cols):
                border = r in (0, rows - 1) or c in (0, cols - 1)
                if border and not grid[r][c]:
                    fail(lines[r], c + 1, "free cell on the border: enclose the room in '#'")
        seen = {base[:2]}
        todo = deque([base[:2]])
        while todo:
            r, c = todo.popleft()
            for dr, dc in DELTAS:
                n = (r + dr, c + dc)
                if not grid[n[0]][n[1]] and n not in seen:
                    seen.add(n)
                    todo.append(n)
        for r in range(rows):
            for c in range(cols):
                if not grid[r][c] and (r, c) not in seen:
                    fail(lines[r], c + 1, "free cell unreachable from the base")
        return Room(grid, base[:2], base[2], name)


class Robot:
    """The robot in a room: it moves or bumps, and counts what it covered."""

    def __init__(self, room):
        self.room = room
        self.pos = room.base
        self.heading = room.heading
        self.visited = {room.base}
        self.collisions = 0
        self.steps = 0

    def act(self, action):
        """Carries out an action; returns "moved", "bumped" or "turned"."""
        self.steps += 1
        if action == LEFT:
            self.heading = (self.heading + 3) % 4
            return "turned"
        if action == RIGHT:
            self.heading = (self.heading + 1) % 4
            return "turned"
        if action != FORWARD:
            raise ValueError(f"action {action} is not 0, 1 or 2")
        dr, dc = DELTAS[self.heading]
        ahead = (self.pos[0] + dr, self.pos[1] + dc)
        if self.room.obstacle[ahead[0]][ahead[1]]:
            self.collisions += 1
            return "bumped"
        self.pos = ahead
        self.visited.add(ahead)
        return "moved"

    @property
    def complete(self):
        return len(self.visited) == self.room.free_cells

    @property
    def coverage_percent(self):
        # As the server computes it, to the bit.
        return 100.0 * (len(self.visited) / self.room.free_cells)
