"""The paper-four benchmark's table: the paper's numbers on their rows, ours beside them."""

from cvf_ros.evaluation import benchmark


def test_papers_numbers_stay_on_their_rows():
    paper = benchmark.PAPER['Angle']['CVF-GS']
    assert paper['GridDTWD'] == 9451.88 and paper['TrainingTime'] == 23.90
    assert paper['IntegrationSpeed'] == 0.04 and benchmark.AFTER_REST not in paper
    assert not set(benchmark.GRID_SPLIT) & set(paper)


def test_rows_the_paper_lacks_show_a_dash_in_its_columns():
    metrics = {method: dict.fromkeys(benchmark.ROWS, 1.0) for method in benchmark.METHODS}
    table = benchmark.format_table({'Angle': {'metrics': metrics, 'settings': {}}})
    rows = {line.split(' | ')[0].lstrip('| '): line.split(' | ') for line in table.split('\n')
            if line.startswith('| ') and not line.startswith('| metric')}
    for name in benchmark.GRID_SPLIT + (benchmark.AFTER_REST,):
        assert rows[name][1:6] == ['1.00'] * 5 and rows[name][6:8] == ['-', '-']
        assert rows[name][8] == '- |'
    assert rows['GridDTWD'][6:] == ['24493', '12838', '9452 |']
